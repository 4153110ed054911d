"""Training samples from generated case folders (numpy only, no torch).

A sample is one frame with ground truth (``has_gt``): the frame resized to the
model input exactly as at inference (:func:`breathvl.perception.onnx_models.
resize_to_input`), its z-depth at the output resolution and, for each name of
the landmark vocabulary, whether the branch's landmark is labelled in the frame and
where (normalized to [0, 1] of the image, corner origin, the model card's
convention).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase
from breathvl.io.case import read_case
from breathvl.io.video import read_frames
from breathvl.perception.model_card import InputSpec
from breathvl.perception.onnx_models import resize_to_input
from breathvl.sim.labels import inside_fov
from breathvl.sim.scope_variation import apply_scope_look, draw_scope_look, fov_mask

INPUT_SIZE = 96
"""Model input, px (square)."""

OUTPUT_STRIDE = 4
"""Both networks output maps at INPUT_SIZE / OUTPUT_STRIDE px."""

INPUT_SPEC = InputSpec(width=INPUT_SIZE, height=INPUT_SIZE, layout="NCHW", color="RGB",
                       scale=1.0 / 255.0, mean=(0.5, 0.5, 0.5), std=(0.25, 0.25, 0.25))
"""How frames are fed to both models (the card's ``input``)."""


@dataclass(frozen=True)
class Samples:
    """Training samples, in case then frame order.

    Attributes:
        images: (N, S, S, 3) uint8 RGB at the model input size.
        depth: (N, s, s) float32 z-depth in mm at the output size, 0 = unknown.
        landmarks: (N, K, 3) float32 rows (labelled 0/1, u, v) per vocabulary name.
        names: the K vocabulary names.
        case: (N,) index into ``cases``; frame: (N,) frame index in its case.
        cases: case folder names.
    """

    images: NDArray[np.uint8]
    depth: NDArray[np.float32]
    landmarks: NDArray[np.float32]
    names: tuple[str, ...]
    case: NDArray[np.int32]
    frame: NDArray[np.int32]
    cases: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def subset(self, idx: NDArray[np.integer]) -> Samples:
        return Samples(self.images[idx], self.depth[idx], self.landmarks[idx], self.names,
                       self.case[idx], self.frame[idx], self.cases)

    def save(self, path: str | Path) -> None:
        np.savez(path, images=self.images, depth=self.depth, landmarks=self.landmarks,
                 names=np.array(self.names), case=self.case, frame=self.frame,
                 cases=np.array(self.cases))

    @staticmethod
    def load(path: str | Path) -> Samples:
        with np.load(path) as z:
            return Samples(z["images"], z["depth"], z["landmarks"],
                           tuple(str(n) for n in z["names"]), z["case"], z["frame"],
                           tuple(str(c) for c in z["cases"]))


def downsample_depth(depth: NDArray[np.floating], size: int) -> NDArray[np.float32]:
    """(H, W) z-depth (0 = no surface) -> (size, size): the mean of the valid depths
    under each output pixel (cv2.INTER_AREA of depth and of the valid mask), 0 where
    fewer than half of them are valid."""
    d = np.asarray(depth, dtype=np.float32)
    valid = (d > 0) & np.isfinite(d)
    dv = np.where(valid, d, 0.0).astype(np.float32)
    num = cv2.resize(dv, (size, size), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    out = np.where(den >= 0.5, num / np.maximum(den, 1e-6), 0.0)
    return out.astype(np.float32)


def landmark_vocabulary(case_dirs: Sequence[str | Path], min_count: int = 20) -> tuple[str, ...]:
    """Branch names labelled at least ``min_count`` times in the cases' ground-truth
    frames, most frequent first (ties by name)."""
    counts: Counter[str] = Counter()
    for d in case_dirs:
        for lb in read_case(d).labels:
            if lb.has_gt:
                counts.update(m.name for m in lb.landmarks)
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    return tuple(n for n, c in ranked if c >= min_count)


def read_samples(case_dirs: Sequence[str | Path], names: Sequence[str]) -> Samples:
    """The samples of every ground-truth frame of the cases (each needs ``depth.npz``,
    written by ``breathvl sim case --depth``).

    Raises InvalidCase for a case without depth or whose depth and video disagree.
    """
    index = {n: k for k, n in enumerate(names)}
    out_size = INPUT_SIZE // OUTPUT_STRIDE
    images, depths, lmks, case_idx, frame_idx = [], [], [], [], []
    for ci, d in enumerate(case_dirs):
        case = read_case(d)
        dpath = Path(d) / "depth.npz"
        if not dpath.is_file():
            raise InvalidCase(f"{d} has no depth.npz (generate it with breathvl sim case --depth)")
        with np.load(dpath) as z:
            gt_depth = z["depth"]
        k = case.intrinsics
        n = 0
        for f, frame in enumerate(read_frames(case.video_path)):
            if f >= len(case.labels):
                break
            n += 1
            lb = case.labels[f]
            if not lb.has_gt:
                continue
            if f >= len(gt_depth) or gt_depth[f].shape != (k.height, k.width):
                raise InvalidCase(f"{dpath}: no {k.width}x{k.height} depth for frame {f}")
            images.append(resize_to_input(frame, INPUT_SPEC))
            depths.append(downsample_depth(gt_depth[f], out_size))
            row = np.zeros((len(names), 3), dtype=np.float32)
            for m in lb.landmarks:
                if m.name in index:
                    row[index[m.name]] = (1.0, m.x / k.width, m.y / k.height)
            lmks.append(row)
            case_idx.append(ci)
            frame_idx.append(f)
        if n != len(case.labels):
            raise InvalidCase(f"{d}: video has {n} frames, labels.jsonl {len(case.labels)}")
    if not images:
        raise InvalidCase("no ground-truth frames in the training cases")
    return Samples(np.stack(images), np.stack(depths), np.stack(lmks), tuple(names),
                   np.asarray(case_idx, np.int32), np.asarray(frame_idx, np.int32),
                   tuple(Path(d).name for d in case_dirs))


def with_scope_looks(batch: Samples, rng: np.random.Generator, fraction: float) -> Samples:
    """``batch`` with a scope look of its own on each frame with probability
    ``fraction``: a look drawn from a random seed (:func:`~breathvl.sim.scope_variation.
    draw_scope_look`) applied at the model input size (:func:`~breathvl.sim.
    scope_variation.apply_scope_look`, highlights from the depth resized to it).

    The geometry stays: a changed frame's depth is unknown (0) in the output cells not
    wholly inside the look's field of view, and its landmarks outside it are not
    labelled, as in a ``varied`` case. The other frames are returned as they are.
    Deterministic for a given ``rng`` state; ``batch`` is not modified.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"scope look fraction must be in [0, 1], got {fraction}")
    pick = rng.random(len(batch)) < fraction
    seeds = rng.integers(0, 2**31 - 1, len(batch))
    if not pick.any():
        return batch
    images, depth, landmarks = batch.images.copy(), batch.depth.copy(), batch.landmarks.copy()
    size, out = images.shape[1], depth.shape[1]
    for i in np.flatnonzero(pick):
        look = draw_scope_look(int(seeds[i]))
        full = cv2.resize(depth[i], (size, size), interpolation=cv2.INTER_LINEAR)
        images[i] = apply_scope_look(images[i], full, look, 0)
        inside = fov_mask(look, size, size)
        if inside.all():
            continue
        cells = cv2.resize(inside.astype(np.float32), (out, out), interpolation=cv2.INTER_AREA)
        depth[i][cells < 1.0 - 1e-6] = 0.0
        for row in landmarks[i]:
            if row[0] > 0 and not inside_fov(inside, row[1] * size, row[2] * size):
                row[:] = 0.0
    return Samples(images, depth, landmarks, batch.names, batch.case, batch.frame, batch.cases)
