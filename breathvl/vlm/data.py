"""Samples as model inputs: token ids, labels and images through the model's own
processor, and the batches of a training step.

Each sample is encoded the way ``transformers serve`` encodes the backend's request:
the processor's chat template over :meth:`~breathvl.vlm.records.VqaSample.messages`
with the generation prompt, the image through the processor, then the answer and the
end-of-sequence token. Only the answer and that token are learned (the prompt's
labels are -100). Every sample is encoded with its motion context, without it
(:func:`~breathvl.vlm.records.without_context`) and, for training, with a shorter
branch list (:func:`~breathvl.vlm.records.with_fewer_branches`) and with a
misleading context (:func:`~breathvl.vlm.records.misleading_contexts`); a batch
takes the second for a ``no_context_fraction`` of its samples, so one model answers
both ways, the fourth for a ``wrong_context_fraction`` of the others, and the third
for a ``fewer_branches_fraction`` of the rest.

:func:`photometric_jitter` changes brightness and colour balance of a batch's
images on the fly (the case-level scope looks of :mod:`breathvl.vlm.plan` do the
rest).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from breathvl.vlm.records import InvalidRecords, VqaSample, without_context

IGNORE = -100
"""The label of a token that is not learned."""


@dataclass(frozen=True)
class Encoded:
    """One sample, encoded.

    Attributes:
        with_context, without_context: (input_ids, labels), 1-D int64 tensors each.
        images: the processor's image tensors of the sample (``pixel_values`` and
            whatever else the processor returns for images), float16 where float.
        prompt_length: tokens before the answer, with the context.
        branch_tokens: which of the answer's tokens (and the end token after it)
            spell the ``branch`` value, a 1-D bool tensor (all False when the
            tokenizer's pieces do not line up with the answer's characters).
        fewer_branches: (input_ids, labels) with the context and a shorter branch
            list (:func:`~breathvl.vlm.records.with_fewer_branches`), or None.
        wrong_context: (input_ids, labels) with a misleading context
            (:func:`~breathvl.vlm.records.misleading_contexts`) and the true answer,
            or None.
    """

    with_context: tuple[Any, Any]
    without_context: tuple[Any, Any]
    images: dict[str, Any]
    prompt_length: int
    branch_tokens: Any = None
    fewer_branches: tuple[Any, Any] | None = None
    wrong_context: tuple[Any, Any] | None = None


def prompt_text(processor: Any, sample: VqaSample) -> str:
    """The prompt as the server renders it (chat template, generation prompt)."""
    return str(processor.apply_chat_template(sample.messages(), add_generation_prompt=True,
                                             tokenize=False))


def load_image(sample: VqaSample) -> Any:
    from PIL import Image

    with Image.open(sample.image) as im:
        return im.convert("RGB")


def _ids(processor: Any, sample: VqaSample, image: Any) -> tuple[Any, Any, dict[str, Any], int]:
    import torch

    prompt = prompt_text(processor, sample)
    eos = processor.tokenizer.eos_token
    enc = processor(text=[prompt + sample.answer + eos], images=[image],
                    add_special_tokens=False, return_tensors="pt")
    head = processor(text=[prompt], images=[image], add_special_tokens=False,
                     return_tensors="pt")["input_ids"]
    ids = enc["input_ids"][0].to(torch.int64)
    n = int(head.shape[1])
    if not bool((ids[:n] == head[0]).all()):
        raise InvalidRecords(f"record {sample.id}: the prompt's tokens change when the answer "
                             "follows (the tokenizer merges across the assistant marker)")
    labels = ids.clone()
    labels[:n] = IGNORE
    images = {k: v for k, v in enc.items() if k not in ("input_ids", "attention_mask")}
    return ids, labels, images, n


_BRANCH_VALUE = re.compile(r'"branch"\s*:\s*"([^"]*)"')


def branch_tokens(tokenizer: Any, answer: str, answer_ids: Any) -> Any:
    """(len(answer_ids),) bool: the tokens of ``answer_ids`` (the answer's tokens as
    they follow the prompt, then the end token) that overlap the characters of the
    ``branch`` value in ``answer``; all False when the answer tokenized alone is not
    those tokens (then there are no offsets to trust)."""
    import torch

    out = torch.zeros(int(answer_ids.shape[0]), dtype=torch.bool)
    m = _BRANCH_VALUE.search(answer)
    if m is None:
        return out
    enc = tokenizer(answer, add_special_tokens=False, return_offsets_mapping=True)
    ids, offsets = list(enc["input_ids"]), list(enc["offset_mapping"])
    if ids != [int(i) for i in answer_ids[:len(ids)].tolist()]:
        return out
    start, end = m.span(1)
    for i, (a, b) in enumerate(offsets):
        out[i] = a < end and b > start
    return out


def encode(processor: Any, sample: VqaSample, fewer: VqaSample | None = None,
           wrong: VqaSample | None = None) -> Encoded:
    """:class:`Encoded` of ``sample`` (both context modes; ``fewer``: the sample with a
    shorter branch list, ``wrong``: the sample with a misleading context, when
    given)."""
    import torch

    image = load_image(sample)
    ids, labels, images, n = _ids(processor, sample, image)
    ids0, labels0, _, _ = _ids(processor, without_context(sample), image)
    short = None
    if fewer is not None:
        ids1, labels1, _, _ = _ids(processor, fewer, image)
        short = (ids1, labels1)
    misled = None
    if wrong is not None:
        ids2, labels2, _, _ = _ids(processor, wrong, image)
        misled = (ids2, labels2)
    images = {k: (v.to(torch.float16) if v.is_floating_point() else v)
              for k, v in images.items()}
    return Encoded((ids, labels), (ids0, labels0), images, n,
                   branch_tokens(processor.tokenizer, sample.answer, ids[n:]), short, misled)


Item = tuple[Any, Any, dict[str, Any], Any]
"""A batch item: input ids, labels, image tensors, branch-token mask (or None)."""


def collate(items: Sequence[Item], pad_id: int, branch_weight: float = 1.0
            ) -> dict[str, Any]:
    """A batch: ids and labels left-padded (``pad_id``, IGNORE: every answer ends at
    the last position, so the logits of the answers are the batch's last few,
    :func:`answer_loss`), the attention mask, the weight of every label (1;
    ``branch_weight`` on the tokens of the ``branch`` value) and the image tensors
    concatenated along their first axis (float32)."""
    import torch

    width = max(int(ids.shape[0]) for ids, _, _, _ in items)
    n = len(items)
    input_ids = torch.full((n, width), pad_id, dtype=torch.int64)
    labels = torch.full((n, width), IGNORE, dtype=torch.int64)
    mask = torch.zeros((n, width), dtype=torch.int64)
    weights = torch.ones((n, width), dtype=torch.float32)
    for i, (ids, lab, _, branch) in enumerate(items):
        k = int(ids.shape[0])
        input_ids[i, width - k:], labels[i, width - k:], mask[i, width - k:] = ids, lab, 1
        if branch is not None and branch_weight != 1.0:
            row = weights[i, width - int(branch.shape[0]):]
            row[branch] = branch_weight
    batch: dict[str, Any] = {"input_ids": input_ids, "labels": labels, "attention_mask": mask,
                             "label_weights": weights}
    for key in items[0][2]:
        parts = [img[key] for _, _, img, _ in items]
        batch[key] = torch.cat([p.float() if p.is_floating_point() else p for p in parts])
    return batch


def pick(data: Sequence[Encoded], index: Sequence[int], rng: np.random.Generator,
         no_context_fraction: float, fewer_branches_fraction: float = 0.0,
         wrong_context_fraction: float = 0.0) -> list[Item]:
    """The batch items of samples ``index``: each without its context with
    probability ``no_context_fraction``, else with its misleading context (when it
    has one) with probability ``wrong_context_fraction``, else with its shorter
    branch list (when it has one) with probability ``fewer_branches_fraction``."""
    for name, v in (("no_context_fraction", no_context_fraction),
                    ("fewer_branches_fraction", fewer_branches_fraction),
                    ("wrong_context_fraction", wrong_context_fraction)):
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {v}")
    drop = rng.random(len(index)) < no_context_fraction
    short = rng.random(len(index)) < fewer_branches_fraction
    # drawn only when asked for, so that runs without it keep their batches
    wrong = (rng.random(len(index)) < wrong_context_fraction if wrong_context_fraction > 0
             else np.zeros(len(index), dtype=bool))
    out = []
    for i, d, f, w in zip(index, drop, short, wrong, strict=True):
        e = data[i]
        if d:
            ids, lab = e.without_context
        elif w and e.wrong_context is not None:
            ids, lab = e.wrong_context
        elif f and e.fewer_branches is not None:
            ids, lab = e.fewer_branches
        else:
            ids, lab = e.with_context
        out.append((ids, lab, e.images, e.branch_tokens))
    return out


def photometric_jitter(pixel_values: Any, rng: np.random.Generator, mean: Sequence[float],
                       std: Sequence[float], gain: float = 0.25, channel: float = 0.08) -> Any:
    """(N, 3, H, W) normalized images with a random brightness gain (1 ± ``gain``,
    log-uniform) and per-channel gains (1 ± ``channel``) each, clipped to the valid
    range; ``mean``, ``std``: the processor's normalization."""
    import torch

    n = pixel_values.shape[0]
    m = torch.tensor(mean, dtype=pixel_values.dtype).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=pixel_values.dtype).view(1, 3, 1, 1)
    g = np.exp(rng.uniform(np.log(1 - gain), np.log(1 + gain), (n, 1)))
    c = rng.uniform(1 - channel, 1 + channel, (n, 3))
    f = torch.tensor(g * c, dtype=pixel_values.dtype).view(n, 3, 1, 1)
    rgb = (pixel_values * s + m) * f
    return (rgb.clamp(0.0, 1.0) - m) / s


def answer_loss(model: Any, batch: dict[str, Any]) -> Any:
    """The cross-entropy of the answer tokens of a :func:`collate` batch, averaged
    with the batch's ``label_weights``, with the language model's head applied to the
    last positions only (``logits_to_keep``: one more than the longest answer), not
    to the whole prompt."""
    import torch.nn.functional as F

    labels = batch["labels"]
    learned = labels != IGNORE
    keep = int(learned.sum(dim=1).max()) + 1
    inputs = {k: v for k, v in batch.items() if k not in ("labels", "label_weights")}
    logits = model(**inputs, logits_to_keep=keep).logits  # (B, keep, V): positions L-keep..
    tail = labels.shape[1] - keep + 1
    target = labels[:, tail:]
    ce = F.cross_entropy(logits[:, :-1].reshape(-1, logits.shape[-1]).float(),
                         target.reshape(-1), ignore_index=IGNORE, reduction="none")
    w = batch["label_weights"][:, tail:].reshape(-1) * (target.reshape(-1) != IGNORE)
    return (ce * w).sum() / w.sum()
