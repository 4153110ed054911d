"""Training loops of the depth and landmark networks (torch; the ``train`` extra).

Deterministic for a given seed and thread count: torch, numpy and the batch order
are seeded, torch runs deterministic algorithms. Each epoch ends with a checkpoint
(``<name>.ckpt``: weights, optimizer, epoch, settings); a run with the same
settings resumes from it.

Losses:
- depth: the scale-invariant log loss (Eigen et al. 2014, λ = 1: the variance of
  ``log pred - log gt`` over an image's valid pixels, so only relative depth is
  learned) plus the mean absolute gradient of that log ratio (sharp walls).
- landmarks: the penalty-reduced focal loss of CenterNet (Zhou et al. 2019) on
  Gaussian heatmaps (σ = ``heatmap_sigma`` output cells) of each labelled name,
  normalized by the number of labelled landmarks.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from breathvl.progress import progress_bar
from breathvl.training.dataset import INPUT_SPEC, Samples, with_scope_looks


@dataclass(frozen=True)
class TrainSettings:
    """One network's training run.

    Attributes:
        epochs, batch_size, lr: AdamW with a cosine schedule from ``lr`` to 2 % of it.
        weight_decay: AdamW's.
        seed: torch / numpy seed (weights, batch order, augmentation).
        threads: torch intra-op threads (results depend on it in the last bits).
        heatmap_sigma: Gaussian σ of the landmark targets, output cells.
        augment: photometric augmentation (gain, gamma, noise) of the frames.
        scope_looks: fraction of the frames of each batch that get a random scope look
            first (:func:`~breathvl.training.dataset.with_scope_looks`: field-of-view
            mask, vignetting, light colour, highlights, films, blur, JPEG), 0-1; 0 =
            frames as rendered. The depth network trains with 0.5, so that it holds on
            real bronchoscopes and still sees every frame as rendered
            (docs/real-scopes.md).
    """

    epochs: int = 10
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int = 2
    heatmap_sigma: float = 1.0
    augment: bool = True
    scope_looks: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.scope_looks <= 1.0:
            raise ValueError(f"scope_looks must be in [0, 1], got {self.scope_looks}")


def seed_everything(seed: int, threads: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def to_input(images: NDArray[np.uint8], rng: np.random.Generator | None = None) -> torch.Tensor:
    """(B, S, S, 3) uint8 -> (B, 3, S, S) float32 normalized as INPUT_SPEC says; with
    ``rng``, a random exposure gain, gamma and sensor noise per image first."""
    x: NDArray[np.float32] = images.astype(np.float32) / np.float32(255.0)
    if rng is not None:
        b = len(x)
        gain = rng.uniform(0.75, 1.3, (b, 1, 1, 1)).astype(np.float32)
        gamma = rng.uniform(0.8, 1.25, (b, 1, 1, 1)).astype(np.float32)
        x = np.clip(np.power(x, gamma) * gain, 0.0, 1.0).astype(np.float32)
        x = x + rng.normal(0.0, 0.01, x.shape).astype(np.float32)
    x = x * np.float32(INPUT_SPEC.scale * 255.0)
    mean = np.asarray(INPUT_SPEC.mean, np.float32)
    std = np.asarray(INPUT_SPEC.std, np.float32)
    x = np.divide(x - mean, std, dtype=np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def scale_invariant_loss(log_pred: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Scale-invariant log loss + log-gradient loss over valid pixels (depth > 0).

    log_pred: (B, 1, h, w) predicted log depth; depth: (B, h, w) ground truth, mm.
    """
    valid = depth > 0
    d = torch.where(valid, log_pred[:, 0] - torch.log(depth.clamp_min(1e-6)),
                    torch.zeros_like(depth))
    n = valid.sum(dim=(1, 2)).clamp_min(1).float()
    mean = d.sum(dim=(1, 2)) / n
    var = (d ** 2).sum(dim=(1, 2)) / n - mean ** 2
    vx = valid[:, :, 1:] & valid[:, :, :-1]
    vy = valid[:, 1:, :] & valid[:, :-1, :]
    gx = (d[:, :, 1:] - d[:, :, :-1]).abs() * vx
    gy = (d[:, 1:, :] - d[:, :-1, :]).abs() * vy
    grad = (gx.sum(dim=(1, 2)) + gy.sum(dim=(1, 2))) / (vx.sum(dim=(1, 2)) +
                                                        vy.sum(dim=(1, 2))).clamp_min(1)
    has = valid.flatten(1).any(dim=1)
    return torch.where(has, var + grad, torch.zeros_like(var)).mean()


def heatmap_targets(landmarks: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """(B, K, 3) rows (labelled, u, v) -> (B, K, size, size) Gaussian targets: 1 at the
    cell holding (u, v), exp(-r²/2σ²) around it (r in cells from that cell's centre),
    all 0 for an unlabelled name."""
    c = torch.arange(size, dtype=torch.float32) + 0.5
    u = (landmarks[..., 1] * size).clamp(0, size - 1e-3)
    v = (landmarks[..., 2] * size).clamp(0, size - 1e-3)
    cu = torch.floor(u) + 0.5
    cv = torch.floor(v) + 0.5
    dx = c[None, None, None, :] - cu[..., None, None]
    dy = c[None, None, :, None] - cv[..., None, None]
    g = torch.exp(-(dx ** 2 + dy ** 2) / (2.0 * sigma * sigma))
    return g * landmarks[..., 0, None, None]


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (α = 2, β = 4), per labelled landmark."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target >= 1.0 - 1e-6
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * (~pos)
    n_pos = pos.sum().clamp_min(1).float()
    return -(pos_loss.sum() + neg_loss.sum()) / n_pos


Loss = Callable[[torch.Tensor, Samples], torch.Tensor]
"""A training loss: (the network's output for a batch, that batch's samples) -> loss."""


def depth_loss(out: torch.Tensor, batch: Samples) -> torch.Tensor:
    return scale_invariant_loss(out, torch.from_numpy(batch.depth))


def make_landmark_loss(settings: TrainSettings) -> Loss:
    def loss(out: torch.Tensor, batch: Samples) -> torch.Tensor:
        t = heatmap_targets(torch.from_numpy(batch.landmarks), out.shape[-1],
                            settings.heatmap_sigma)
        return focal_loss(out, t)
    return loss


def _settings_key(name: str, settings: TrainSettings, n: int) -> str:
    return json.dumps({"name": name, "settings": asdict(settings), "samples": n}, sort_keys=True)


def train(net: nn.Module, name: str, data: Samples, loss_fn: Loss, settings: TrainSettings,
          ckpt_dir: Path, progress: bool = True) -> dict[str, Any]:
    """Train ``net`` in place on ``data``; returns the training log (loss per epoch,
    seconds). Resumes from ``ckpt_dir/<name>.ckpt`` when it has the same settings."""
    seed_everything(settings.seed, settings.threads)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    ckpt = ckpt_dir / f"{name}.ckpt"
    key = _settings_key(name, settings, len(data))
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    steps_per_epoch = math.ceil(len(data) / settings.batch_size)
    total = steps_per_epoch * settings.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    log: dict[str, Any] = {"epochs": [], "seconds": 0.0}
    start = 0
    if ckpt.is_file():
        state = torch.load(ckpt, weights_only=False)
        if state.get("key") == key:
            net.load_state_dict(state["model"])
            opt.load_state_dict(state["opt"])
            sched.load_state_dict(state["sched"])
            log = state["log"]
            start = int(state["epoch"])
    t0 = time.perf_counter() - float(log["seconds"])
    for epoch in range(start, settings.epochs):
        # one generator per epoch: resuming reproduces the same order and augmentation
        rng = np.random.default_rng([settings.seed, epoch])
        looks = np.random.default_rng([settings.seed, epoch, 1])  # its own stream
        torch.manual_seed(settings.seed * 1000 + epoch)
        order = rng.permutation(len(data))
        net.train()
        losses = []
        bar = progress_bar(range(steps_per_epoch), desc=f"{name} {epoch + 1}/{settings.epochs}",
                           unit="batch", disable=not progress, leave=False)
        for s in bar:
            idx = np.sort(order[s * settings.batch_size:(s + 1) * settings.batch_size])
            batch = data.subset(idx)
            if settings.scope_looks > 0:
                batch = with_scope_looks(batch, looks, settings.scope_looks)
            x = to_input(batch.images, rng if settings.augment else None)
            loss = loss_fn(net(x), batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
        log["epochs"].append({"epoch": epoch + 1, "loss": float(np.mean(losses))})
        log["seconds"] = time.perf_counter() - t0
        if progress:
            print(f"{name}: epoch {epoch + 1}/{settings.epochs} loss {np.mean(losses):.4f} "
                  f"({log['seconds']:.0f} s)", flush=True)
        torch.save({"key": key, "model": net.state_dict(), "opt": opt.state_dict(),
                    "sched": sched.state_dict(), "epoch": epoch + 1, "log": log}, ckpt)
    net.eval()
    return log


@torch.no_grad()
def predict(net: nn.Module, images: NDArray[np.uint8], batch: int = 64) -> NDArray[np.float32]:
    """The network's raw output for (N, S, S, 3) uint8 images, eval mode."""
    net.eval()
    outs = [net(to_input(images[i:i + batch])).numpy() for i in range(0, len(images), batch)]
    return np.concatenate(outs).astype(np.float32)
