"""``breathvl vlm train``: a vision-language model trained on VQA export records.

From scratch (no ``base``): a tokenizer trained on the records' prompts and answers
(:mod:`breathvl.vlm.tokenizer`), a model of :class:`~breathvl.vlm.architecture.ModelSpec`
built from configurations (:mod:`breathvl.vlm.architecture`), its vision tower
pretrained on the frames (:mod:`breathvl.vlm.vision`), then all of it trained. With a
``base`` checkpoint (a folder ``transformers`` loads with ``AutoProcessor`` and
``AutoModelForImageTextToText``, such as a hospital's own): its processor and chat
template as they are, LoRA adapters (``peft``) on its linear layers trained, then
merged into the weights, so the result is a plain checkpoint of the same family that
any engine serves.

Either way the samples are those of :mod:`breathvl.vlm.data` (the backend's
messages through the model's processor; with and without the motion context), the
loss the cross-entropy of the answer's tokens (:func:`~breathvl.vlm.data.answer_loss`),
AdamW with a linear warm-up and a
cosine decay to a tenth, gradients clipped at 1. The result, in ``out``: the
checkpoint (``config.json``, ``model.safetensors``, the processor's and tokenizer's
files, ``chat_template.jinja``, ``generation_config.json``; weights stored as
float16, served as float32) and ``training.json`` (settings, data, the loss curve,
times, and greedy answers on the export's test split: parse rate and branch
accuracy with and without the context).
"""

from __future__ import annotations

import json
import math
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from breathvl import __version__
from breathvl.errors import BreathVLError
from breathvl.semantic.answer import Answer
from breathvl.semantic.prompts import load_prompt
from breathvl.vlm.architecture import (
    SMALL,
    ModelSpec,
    build_model,
    build_processor,
    parameter_count,
)
from breathvl.vlm.data import (
    Encoded,
    answer_loss,
    collate,
    encode,
    photometric_jitter,
    pick,
    prompt_text,
)
from breathvl.vlm.records import (
    VqaSample,
    misleading_contexts,
    read_export,
    with_fewer_branches,
    with_other_context,
    without_context,
)
from breathvl.vlm.tokenizer import (
    DEFAULT_MIN_FREQUENCY,
    DEFAULT_VOCAB_SIZE,
    train_tokenizer,
    wrap_tokenizer,
)
from breathvl.vlm.vision import pretrain_vision

TRAINING_FILE = "training.json"
MAX_NEW_TOKENS = 160
"""Longest answer generated when validating (answers are 15 to 60 tokens)."""


class TrainingFailed(BreathVLError):
    """Training cannot start or went wrong (no data, a base that does not load)."""


@dataclass(frozen=True)
class VlmTrainSettings:
    """How to train.

    Attributes:
        steps: optimizer steps.
        batch_size: samples per step.
        lr: peak learning rate (from scratch; a LoRA run typically uses less).
        warmup: steps of linear warm-up.
        weight_decay: AdamW's.
        no_context_fraction: share of a batch's samples shown without their motion
            context.
        fewer_branches_fraction: share of the other samples shown with a shorter
            branch list (:func:`~breathvl.vlm.records.with_fewer_branches`).
        wrong_context_fraction: share of the samples with a context shown with a
            misleading one, the answer still the truth
            (:func:`~breathvl.vlm.records.misleading_contexts`): in the tracker the
            context is the tracker's own estimate, and it can be wrong. Off in the
            shipped model: tried at 0.25, it answered a wrong context right more
            often but the true one less (docs/vlm-model-card.md).
        branch_weight: weight of the tokens of the answer's ``branch`` value in the
            loss (the others weigh 1): the branch is what the tracker needs most, and
            one token among many coordinates would get little of the gradient.
        vision_lr_scale: the vision tower's and projector's learning rate is the
            language model's times this (from scratch).
        vision_steps, vision_batch_size, vision_lr: the vision tower's pretraining
            before the whole model is trained (from scratch only; 0 steps: none):
            :mod:`breathvl.vlm.vision`.
        jitter: random brightness and colour balance on the images.
        seed: of the initialization, the batches and the jitter.
        vocab_size, tokenizer_min_frequency: of the tokenizer trained from scratch
            (:func:`~breathvl.vlm.tokenizer.train_tokenizer`).
        spec: the model's sizes (from scratch).
        lora_r, lora_alpha, lora_dropout: the adapters of a ``base`` run.
        threads: torch's CPU threads (None: torch's default).
        device: ``auto`` (CUDA when there is one), ``cpu`` or ``cuda``.
        validate: test-split samples answered greedily at the end (0: none).
        log_every: steps per line of the loss log.
    """

    steps: int = 1500
    batch_size: int = 16
    lr: float = 1e-3
    warmup: int = 100
    weight_decay: float = 0.01
    no_context_fraction: float = 0.3
    fewer_branches_fraction: float = 0.5
    wrong_context_fraction: float = 0.0
    branch_weight: float = 2.0
    vision_lr_scale: float = 1.0
    vision_steps: int = 400
    vision_batch_size: int = 64
    vision_lr: float = 1e-3
    jitter: bool = True
    seed: int = 0
    vocab_size: int = DEFAULT_VOCAB_SIZE
    tokenizer_min_frequency: int = DEFAULT_MIN_FREQUENCY
    spec: ModelSpec = field(default_factory=lambda: SMALL)
    lora_r: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.05
    threads: int | None = None
    device: str = "auto"
    validate: int = 100
    log_every: int = 50

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise TrainingFailed(f"steps and batch size must be at least 1, got {self.steps} "
                                 f"and {self.batch_size}")
        for name in ("no_context_fraction", "fewer_branches_fraction",
                     "wrong_context_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise TrainingFailed(f"{name.replace('_', ' ')} must be in [0, 1], got {v}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise TrainingFailed(f"device must be auto, cpu or cuda, got {self.device!r}")


def learning_rate(step: int, settings: VlmTrainSettings) -> float:
    """The learning rate at ``step`` (0-based): linear warm-up to ``lr``, then a
    cosine decay to ``lr / 10`` at the last step."""
    if step < settings.warmup:
        return settings.lr * (step + 1) / settings.warmup
    span = max(1, settings.steps - settings.warmup - 1)
    t = min(1.0, (step - settings.warmup) / span)
    return settings.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * t)))


def tokenizer_texts(samples: Sequence[VqaSample]) -> list[str]:
    """What the tokenizer is trained on: every distinct prompt (the user text with and
    without the context) and every distinct answer once, and the system text once
    per distinct prompt (each prompt has it); in order of first appearance."""
    users: dict[str, str] = {}
    for s in samples:
        for u in (s.user, without_context(s).user):
            users.setdefault(u, s.system)
    answers = dict.fromkeys(s.answer for s in samples)
    return [*users, *answers, *(system for system in users.values() if system)]


def _has_split(export: str | Path, split: str) -> bool:
    path = Path(export) / f"{split}.jsonl"
    return path.is_file() and path.stat().st_size > 0


def _device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainingFailed("--device cuda, but torch sees no CUDA device")
    return name


def _from_base(base: Path, settings: VlmTrainSettings) -> tuple[Any, Any]:
    from peft import LoraConfig, get_peft_model
    from transformers import AutoModelForImageTextToText, AutoProcessor

    try:
        processor = AutoProcessor.from_pretrained(base)
        model = AutoModelForImageTextToText.from_pretrained(base, dtype="float32")
    except (OSError, ValueError, KeyError) as e:
        raise TrainingFailed(f"--base {base} is not a checkpoint transformers loads as an "
                             f"image-text-to-text model: {e}") from None
    if getattr(processor, "tokenizer", None) is None or not processor.chat_template:
        raise TrainingFailed(f"--base {base}: its processor has no tokenizer or chat template")
    lora = LoraConfig(r=settings.lora_r, lora_alpha=settings.lora_alpha,
                      lora_dropout=settings.lora_dropout, target_modules="all-linear")
    return processor, get_peft_model(model, lora)


def _scratch(samples: Sequence[VqaSample], settings: VlmTrainSettings) -> tuple[Any, Any]:
    tok = wrap_tokenizer(train_tokenizer(tokenizer_texts(samples), settings.vocab_size,
                                         settings.tokenizer_min_frequency))
    return build_processor(tok, settings.spec), build_model(tok, settings.spec, settings.seed)


def _param_groups(model: Any, vision_scale: float) -> list[dict[str, Any]]:
    """The trainable parameters in two groups: the vision tower and projector (their
    learning rate times ``vision_scale``) and the rest."""
    vision: list[Any] = []
    rest: list[Any] = []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (vision if ("vision_tower" in name or "multi_modal_projector" in name)
         else rest).append(p)
    groups = [{"params": rest, "lr_scale": 1.0}]
    if vision:
        groups.append({"params": vision, "lr_scale": vision_scale})
    return groups


def _normalization(processor: Any) -> tuple[list[float], list[float]] | None:
    ip = getattr(processor, "image_processor", None)
    mean, std = getattr(ip, "image_mean", None), getattr(ip, "image_std", None)
    if mean is None or std is None or len(mean) != 3 or len(std) != 3:
        return None
    return [float(v) for v in mean], [float(v) for v in std]


def answer_greedily(model: Any, processor: Any, sample: VqaSample,
                    max_new_tokens: int = MAX_NEW_TOKENS) -> str:
    """The model's greedy answer to ``sample``'s prompt, as the server decodes it."""
    import torch

    from breathvl.vlm.data import load_image

    enc = processor(text=[prompt_text(processor, sample)], images=[load_image(sample)],
                    add_special_tokens=False, return_tensors="pt")
    dev = next(model.parameters()).device
    enc = {k: (v.to(dev, torch.float32) if v.is_floating_point() else v.to(dev))
           for k, v in enc.items()}
    with torch.no_grad():
        out = model.generate(**enc, max_new_tokens=max_new_tokens, do_sample=False)
    return str(processor.decode(out[0, enc["input_ids"].shape[1]:], skip_special_tokens=True))


VALIDATION_MODES = ("with_motion_context", "without_motion_context", "with_wrong_context")
"""How :func:`validate` asks: the true context, none, a misleading one
(:func:`~breathvl.vlm.records.misleading_contexts`, among the samples asked)."""


def validate(model: Any, processor: Any, samples: Sequence[VqaSample],
             seed: int = 0) -> dict[str, Any]:
    """Greedy answers to ``samples`` in every :data:`VALIDATION_MODES` mode: the share
    that parse as the backend's answer and the branch accuracy (an unparseable answer
    counts as wrong; ``with_wrong_context`` over the samples that have one)."""
    model.eval()
    result: dict[str, Any] = {"samples": len(samples)}
    prompt = load_prompt()
    misled = misleading_contexts(samples, np.random.default_rng(seed))
    asked = {
        "with_motion_context": list(samples),
        "without_motion_context": [without_context(s) for s in samples],
        "with_wrong_context": [q for s, w in zip(samples, misled, strict=True)
                               if w is not None
                               and (q := with_other_context(s, w, prompt)) is not None],
    }
    for mode in VALIDATION_MODES:
        parsed = right = 0
        for q in asked[mode]:
            text = answer_greedily(model, processor, q)
            try:
                got = Answer.model_validate_json(text)
            except ValueError:
                continue
            parsed += 1
            right += got.branch == Answer.model_validate_json(q.answer).branch
        n = max(1, len(asked[mode]))
        result[mode] = {"samples": len(asked[mode]), "parse_rate": parsed / n,
                        "branch_acc": right / n}
    return result


def _save(model: Any, processor: Any, out: Path) -> None:
    import torch

    out.mkdir(parents=True, exist_ok=True)
    model = model.to("cpu").to(torch.float16)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    model.to(torch.float32)


def train_vlm(exports: Sequence[str | Path], out: str | Path,
              settings: VlmTrainSettings | None = None, base: str | Path | None = None,
              log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Train on the ``train`` split of every export in ``exports`` and write the
    checkpoint and ``training.json`` into ``out`` (module docstring). Returns what
    ``training.json`` holds.

    Raises:
        InvalidRecords: an export that cannot be read.
        TrainingFailed: bad settings, a base that does not load.
    """
    import torch

    cfg = settings or VlmTrainSettings()
    say = log or (lambda _m: None)
    t_start = time.perf_counter()
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    train = [s for e in exports for s in read_export(e, "train")]
    test = [s for e in exports if _has_split(e, "test") for s in read_export(e, "test")]
    device = _device(cfg.device)
    torch.manual_seed(cfg.seed)
    if base is None:
        processor, model = _scratch(train, cfg)
    else:
        processor, model = _from_base(Path(base), cfg)
    say(f"vlm train: {len(train)} samples, {len(test)} test samples, "
        f"{parameter_count(model) / 1e6:.2f} M parameters"
        + (f" (LoRA on {base})" if base is not None else " (from scratch)")
        + f", {device}")

    t = time.perf_counter()
    prompt = load_prompt()
    list_rng = np.random.default_rng(cfg.seed + 3)
    wrong = (misleading_contexts(train, np.random.default_rng(cfg.seed + 5))
             if cfg.wrong_context_fraction > 0 else [None] * len(train))
    data: list[Encoded] = [
        encode(processor, s, with_fewer_branches(s, prompt, list_rng)
               if cfg.fewer_branches_fraction > 0 else None,
               with_other_context(s, w, prompt) if w is not None else None)
        for s, w in zip(train, wrong, strict=True)]
    t_encode = time.perf_counter() - t
    lengths = [int(d.with_context[0].shape[0]) for d in data]
    answer_lengths = [int(d.with_context[0].shape[0]) - d.prompt_length for d in data]
    say(f"vlm train: encoded in {t_encode:.0f} s; sequence {min(lengths)}-{max(lengths)} "
        f"tokens, answers {min(answer_lengths)}-{max(answer_lengths)}")

    model.to(device)
    vision_log: list[dict[str, float]] = []
    t = time.perf_counter()
    if base is None and cfg.vision_steps > 0:
        vision_log = pretrain_vision(
            model, data, train, cfg.spec.image_size // cfg.spec.patch_size, cfg.vision_steps,
            cfg.vision_batch_size, cfg.vision_lr, cfg.seed,
            _normalization(processor) if cfg.jitter else None, say, cfg.log_every)
    t_vision = time.perf_counter() - t
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    groups = _param_groups(model, cfg.vision_lr_scale if base is None else 1.0)
    opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    norm = _normalization(processor) if cfg.jitter else None
    pad = processor.tokenizer.pad_token_id
    if pad is None:
        pad = processor.tokenizer.eos_token_id
    order: list[int] = []
    losses: list[dict[str, float]] = []
    window: list[float] = []
    t = time.perf_counter()
    for step in range(cfg.steps):
        if len(order) < cfg.batch_size:
            order += [int(i) for i in rng.permutation(len(data))]
        index, order = order[:cfg.batch_size], order[cfg.batch_size:]
        batch = collate(pick(data, index, rng, cfg.no_context_fraction,
                             cfg.fewer_branches_fraction, cfg.wrong_context_fraction),
                        int(pad), cfg.branch_weight)
        if norm is not None and batch.get("pixel_values") is not None \
                and batch["pixel_values"].dim() == 4:
            batch["pixel_values"] = photometric_jitter(batch["pixel_values"], rng, *norm)
        batch = {k: v.to(device) for k, v in batch.items()}
        for g in opt.param_groups:
            g["lr"] = learning_rate(step, cfg) * g["lr_scale"]
        loss = answer_loss(model, batch)
        if not torch.isfinite(loss):
            raise TrainingFailed(f"the loss is {loss.item()} at step {step}; lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        window.append(float(loss.item()))
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            elapsed = time.perf_counter() - t
            losses.append({"step": step + 1, "loss": float(np.mean(window)),
                           "lr": learning_rate(step, cfg), "elapsed_s": round(elapsed, 1)})
            say(f"vlm train: step {step + 1}/{cfg.steps} loss {np.mean(window):.4f} "
                f"({elapsed / (step + 1):.2f} s/step)")
            window = []
    t_train = time.perf_counter() - t

    if base is not None:
        model = model.merge_and_unload()
    model.to("cpu")
    outdir = Path(out)
    _save(model, processor, outdir)
    check: dict[str, Any] = {}
    t = time.perf_counter()
    if cfg.validate and test:
        pick_rng = np.random.default_rng(cfg.seed + 1)
        chosen = sorted(pick_rng.choice(len(test), min(cfg.validate, len(test)),
                                        replace=False).tolist())
        check = validate(model, processor, [test[i] for i in chosen])
        say("vlm train: test split " + ", ".join(
            f"{m}: parse {check[m]['parse_rate']:.3f}, branch {check[m]['branch_acc']:.3f}"
            for m in VALIDATION_MODES))
    t_val = time.perf_counter() - t
    summary = {
        "generator": f"breathvl {__version__}",
        "base": str(base) if base is not None else None,
        "settings": {**asdict(cfg), "spec": cfg.spec.to_dict()},
        "exports": [str(Path(e)) for e in exports],
        "samples": len(train), "test_samples": len(test),
        "cases": sorted({s.case for s in train}),
        "parameters": parameter_count(model),
        "sequence_tokens": {"min": min(lengths), "max": max(lengths),
                            "mean": float(np.mean(lengths))},
        "answer_tokens": {"min": min(answer_lengths), "max": max(answer_lengths),
                          "mean": float(np.mean(answer_lengths))},
        "losses": losses, "vision_losses": vision_log, "validation": check,
        "timing_s": {"encode": round(t_encode, 1), "vision": round(t_vision, 1),
                     "train": round(t_train, 1),
                     "validate": round(t_val, 1),
                     "total": round(time.perf_counter() - t_start, 1)},
        "machine": {"python": platform.python_version(), "torch": torch.__version__,
                    "threads": torch.get_num_threads(), "device": device,
                    "cpu": platform.processor() or platform.machine()},
    }
    (outdir / TRAINING_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return summary
