"""The VLM's model card, ``vlm-card.json`` in the model folder.

Written by ``make vlm`` (:mod:`breathvl.vlm.pipeline`) from what it did: the
architecture and size, the data (which phantoms, how many samples), the training
settings and time, and the measured figures: ``breathvl vqa eval`` of the served
model and of the atlas on the same unseen phantoms, with and without the motion
context, and the *context echo*: the branch accuracy of answering the motion
context's last branch, whatever the image shows (how much of a with-context figure
the context alone gives). ``breathvl vlm serve`` names the model after its
``name`` and ``version``. docs/vlm-model-card.md is the card for people.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from breathvl.vlm.engine import CARD_FILE

CARD_FORMAT = 1
NAME = "breathvl-vlm"
VERSION = "1.0.0"
MODES = ("with_motion_context", "without_motion_context")

LIMITS = (
    "Trained and measured on rendered phantoms only (the project's generator, its "
    "branch names and tree shapes); no real bronchoscopy was seen. A real patient's "
    "tree, with other names or another branch count, is outside what it learned.",
    "Its tokenizer was trained on the brea-vl-v1 prompt: another prompt file needs a "
    "new tokenizer and model.",
    "With the motion context it relies on it: its with-context accuracy is the "
    "context's last branch's (context_echo), and a misleading context is repeated; in "
    "the tracker, where the context comes from its own estimates, its answers make the "
    "track worse than none (docs/vlm-model-card.md).",
    "Insertion depth to 0.1 and landmark positions to 16 px of the 448-px model image, "
    "by construction of its answers; the description names the degradations only.",
    "transformers serve ignores response_format and logprobs: the JSON is the model's "
    "own, and the backend's confidence is its assumed 0.75.",
)


def _mode_figures(report: dict[str, Any], mode: str) -> dict[str, Any]:
    m = report[mode]
    frames = int(m.get("frames", 0))
    rejected = int(m.get("rejected", 0))
    keys = ("branch_acc", "branch_f1", "depth_mae", "depth_rmse", "lmk_f1_1", "lmk_f1_0.1")
    return {**{k: m.get(k) for k in keys}, "frames": frames, "rejected": rejected,
            "rejected_reasons": m.get("rejected_reasons", {}),
            "parse_rate": (frames - rejected) / frames if frames else None,
            "latency_ms": m.get("latency_ms", {})}


def figures(report: dict[str, Any]) -> dict[str, Any]:
    """The card's figures of one ``semantic.json``, per mode."""
    return {mode: _mode_figures(report, mode) for mode in MODES}


def echo_accuracy(predictions: Path) -> dict[str, float | None]:
    """Branch accuracy of answering the motion context's last branch (none when the
    context is empty) on the frames of a ``predictions.jsonl`` of ``breathvl vqa
    eval``: the mean over cases (as ``branch_acc``) and pooled."""
    per_case: dict[str, list[bool]] = defaultdict(list)
    with predictions.open() as f:
        for line in f:
            rec = json.loads(line)
            gt = rec["gt"]["branch"]
            if gt is None:
                continue
            ctx = rec.get("motion_context") or []
            per_case[rec["case"]].append(bool(ctx) and ctx[-1] == gt)
    if not per_case:
        return {"mean_over_cases": None, "pooled": None}
    means = [sum(v) / len(v) for v in per_case.values()]
    pooled = [x for v in per_case.values() for x in v]
    return {"mean_over_cases": sum(means) / len(means), "pooled": sum(pooled) / len(pooled)}


def write_card(model_dir: Path, training: dict[str, Any], vlm: dict[str, Any],
               atlas: dict[str, Any], echo: dict[str, float | None],
               train_cases: list[dict[str, Any]], eval_cases: list[dict[str, Any]],
               timing: dict[str, float]) -> Path:
    """Write ``model_dir/vlm-card.json`` (module docstring); returns its path."""
    config = json.loads((model_dir / "config.json").read_text())
    settings = training.get("settings", {})
    card = {
        "format_version": CARD_FORMAT,
        "name": NAME,
        "version": VERSION,
        "architecture": {
            "class": (config.get("architectures") or ["?"])[0],
            "vision": config.get("vision_config", {}).get("model_type"),
            "text": config.get("text_config", {}).get("model_type"),
            "spec": settings.get("spec"),
            "parameters": training.get("parameters"),
        },
        "served_as": "transformers serve <model> --device cpu --dtype float32 "
                     "(breathvl vlm serve); weights stored as float16",
        "prompt": "brea-vl-v1 (breathvl/semantic/prompts), motion context as text",
        "answer": "the openai backend's JSON, keys branch, insertion_depth, landmarks, "
                  "description; depth to 0.1, landmarks to 16 px, description = the "
                  "degradations (breathvl.vlm.records.compact_answer)",
        "training": {
            "from_scratch": training.get("base") is None,
            "samples": training.get("samples"),
            "test_samples": training.get("test_samples"),
            "settings": settings,
            "timing_s": training.get("timing_s"),
            "machine": training.get("machine"),
            "final_loss": (training.get("losses") or [{}])[-1].get("loss"),
            "test_split": training.get("validation"),
        },
        "data": {
            "train_cases": train_cases,
            "eval_cases": eval_cases,
            "note": "phantoms of seeds apart from the tracking bench's and the perception "
                    "models' (breathvl.vlm.plan); training scope looks varied and as "
                    "rendered in turn; evaluation as rendered, every 5th labelled frame",
        },
        "metrics": {
            "vlm": figures(vlm),
            "atlas": figures(atlas),
            "context_echo": echo,
            "eval_wall_s": {"vlm": vlm.get("wall_s"), "atlas": atlas.get("wall_s")},
        },
        "build_timing_s": timing,
        "limits": list(LIMITS),
    }
    path = model_dir / CARD_FILE
    path.write_text(json.dumps(card, indent=2) + "\n")
    return path
