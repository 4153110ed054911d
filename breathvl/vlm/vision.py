"""Pretraining the vision tower of a model built from scratch, before the whole model
is trained on the conversations.

Why: trained end to end from random weights, the language model learns the text's
shortcuts (the motion context, the commonest branch) long before a randomly
initialized vision tower carries anything, and the tower's features then grow in
norm without learning (the language model normalizes them, so their scale is free,
and Adam's steps, orthogonal to them, only lengthen them: measured here, the
projected image features ended 80 to 4000 times the norm of a text embedding, and
the model answered every frame without a context with the same branch). Every
vision-language model starts from a pretrained vision encoder; there is none to
download here, so this module pretrains one on the training frames, with labels the
export's answers already hold:

- per patch: whether a branch lumen's centre (an answer landmark) lies in it
  (binary cross-entropy), which teaches where the lumens are;
- per image: the branch (cross-entropy over the training answers' branch names),
  the insertion depth (cross-entropy over the answer's 0.1 steps) and each
  degradation (binary cross-entropy) of the answer's description.

Small linear heads read the tower's normalized output (its ``last_hidden_state``)
and are thrown away afterwards; only the tower is kept and trained on with the rest
of the model. The images are those of the conversations (the processor's, with the
same photometric jitter), so the tower learns on exactly what it later sees.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from breathvl.semantic.answer import MODEL_IMAGE_SIZE
from breathvl.vlm.data import Encoded, photometric_jitter
from breathvl.vlm.records import CLEAR_VIEW, DEPTH_STEP, VqaSample

DEGRADATIONS = ("motion blur", "bubbles", "fluid", "overexposure", "underexposure")
"""The simulator's degradations as the compact answer's description writes them."""


@dataclass(frozen=True)
class VisionTargets:
    """The pretraining labels of a set of samples.

    Attributes:
        lumens: (N, G, G) float32, 1 where a patch of the G × G grid holds a lumen
            centre.
        branch: (N,) int64, index into ``branch_names``.
        depth: (N,) int64, the depth's step index (0 .. 1 / DEPTH_STEP).
        degradations: (N, len(DEGRADATIONS)) float32.
        branch_names: the classes of ``branch``.
    """

    lumens: Any
    branch: Any
    depth: Any
    degradations: Any
    branch_names: tuple[str, ...]


def vision_targets(samples: Sequence[VqaSample], grid: int) -> VisionTargets:
    """The labels of ``samples`` (their compact answers) on a ``grid`` × ``grid``
    patch grid of the model image."""
    import torch

    answers = [json.loads(s.answer) for s in samples]
    names = tuple(sorted({a["branch"] for a in answers}))
    index = {n: i for i, n in enumerate(names)}
    n = len(samples)
    lumens = torch.zeros((n, grid, grid), dtype=torch.float32)
    branch = torch.zeros(n, dtype=torch.int64)
    depth = torch.zeros(n, dtype=torch.int64)
    degr = torch.zeros((n, len(DEGRADATIONS)), dtype=torch.float32)
    cell = MODEL_IMAGE_SIZE / grid
    for i, a in enumerate(answers):
        branch[i] = index[a["branch"]]
        depth[i] = int(round(float(a["insertion_depth"]) / DEPTH_STEP))
        for lm in a["landmarks"]:
            gx = min(grid - 1, max(0, int(float(lm["x"]) // cell)))
            gy = min(grid - 1, max(0, int(float(lm["y"]) // cell)))
            lumens[i, gy, gx] = 1.0
        words = [] if a["description"] == CLEAR_VIEW else str(a["description"]).split(", ")
        for k, d in enumerate(DEGRADATIONS):
            degr[i, k] = float(d in words)
    return VisionTargets(lumens, branch, depth, degr, names)


def pretrain_vision(model: Any, data: Sequence[Encoded], samples: Sequence[VqaSample],
                    grid: int, steps: int, batch_size: int, lr: float, seed: int,
                    normalization: tuple[list[float], list[float]] | None,
                    log: Callable[[str], None] | None = None, log_every: int = 50
                    ) -> list[dict[str, float]]:
    """Pretrain ``model``'s vision tower (a LLaVA model built from scratch) on the
    frames of ``data`` with the labels of ``samples`` (same order) for ``steps``
    AdamW steps; returns the loss log. The heads are discarded."""
    import torch
    import torch.nn.functional as F

    say = log or (lambda _m: None)
    tower = model.model.vision_tower
    hidden = int(tower.config.hidden_size)
    targets = vision_targets(samples, grid)
    heads = torch.nn.ModuleDict({
        "lumen": torch.nn.Linear(hidden, 1),
        "branch": torch.nn.Linear(hidden, len(targets.branch_names)),
        "depth": torch.nn.Linear(hidden, int(round(1 / DEPTH_STEP)) + 1),
        "degradations": torch.nn.Linear(hidden, len(DEGRADATIONS)),
    })
    pixels = torch.cat([d.images["pixel_values"] for d in data])  # float16, (N, 3, H, W)
    params = [*tower.parameters(), *heads.parameters()]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    rng = np.random.default_rng(seed + 7)
    tower.train()
    history: list[dict[str, float]] = []
    window: list[float] = []
    t0 = time.perf_counter()
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(data), batch_size))
        px = pixels[idx].float()
        if normalization is not None:
            px = photometric_jitter(px, rng, *normalization)
        for g in opt.param_groups:
            g["lr"] = lr * min(1.0, (step + 1) / 50) * (0.1 + 0.9 * (1 - step / steps))
        tokens = tower(pixel_values=px).last_hidden_state  # (B, G*G, hidden), normalized
        pooled = tokens.mean(dim=1)
        loss = (F.binary_cross_entropy_with_logits(
                    heads["lumen"](tokens).squeeze(-1), targets.lumens[idx].reshape(len(idx), -1),
                    pos_weight=torch.tensor(8.0))
                + F.cross_entropy(heads["branch"](pooled), targets.branch[idx])
                + F.cross_entropy(heads["depth"](pooled), targets.depth[idx])
                + F.binary_cross_entropy_with_logits(heads["degradations"](pooled),
                                                     targets.degradations[idx]))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        window.append(float(loss.item()))
        if (step + 1) % log_every == 0 or step + 1 == steps:
            elapsed = time.perf_counter() - t0
            history.append({"step": step + 1, "loss": float(np.mean(window)),
                            "elapsed_s": round(elapsed, 1)})
            say(f"vlm vision: step {step + 1}/{steps} loss {np.mean(window):.4f} "
                f"({elapsed / (step + 1):.2f} s/step)")
            window = []
    return history
