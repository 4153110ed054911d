"""Anatomical landmarks from an ONNX model: the ``onnx`` LandmarkDetector.

The model's card (``docs/model-card.md``) names the branch of each output row or
heatmap and says whether visibilities are logits or probabilities. Positions come
out normalized to the model input ([0, 1], corner origin) and are mapped back to the
frame's pixels as ``x = u * W``, ``y = v * H`` (corner origin), whatever the resize.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from breathvl.perception.base import LandmarkDetection, check_frame
from breathvl.perception.model_card import InvalidModel, LandmarkCard, LandmarkOutputSpec
from breathvl.perception.onnx_models import Provider, load_onnx_model


def _sigmoid(x: NDArray[np.float64]) -> NDArray[np.float64]:
    out: NDArray[np.float64] = 0.5 * (1.0 + np.tanh(0.5 * x))
    return out


def _to_probability(v: NDArray[np.float64], visibility: str) -> NDArray[np.float64]:
    v = np.where(np.isfinite(v), v, -np.inf if visibility == "logit" else 0.0)
    if visibility == "logit":
        return _sigmoid(v)
    out: NDArray[np.float64] = np.clip(v, 0.0, 1.0)
    return out


def _parabola_offset(left: float, centre: float, right: float) -> float:
    """Sub-pixel offset of a peak from three samples, in [-0.5, 0.5]."""
    den = left - 2.0 * centre + right
    if den >= 0.0:  # not a strict maximum: keep the sample
        return 0.0
    return float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))


def decode_heatmaps(maps: NDArray[np.float32], spec: LandmarkOutputSpec
                    ) -> NDArray[np.float64]:
    """Positions and visibilities from per-landmark heatmaps.

    Args:
        maps: (N, h, w) heatmaps; map pixel (i, j) covers [j, j+1] x [i, i+1] in map
            pixels (corner origin), i.e. its centre is at (j + 0.5, i + 0.5).
        spec: the card's ``output`` (``visibility``, ``position``, ``window``).
    Returns:
        (N, 3) float64 rows (visibility in [0, 1], u, v) with u, v normalized to
        [0, 1] of the map (and so of the model input), corner origin.
    """
    n, h, w = maps.shape
    out = np.zeros((n, 3), dtype=np.float64)
    for k in range(n):
        raw = maps[k].astype(np.float64)
        prob = _to_probability(raw, spec.visibility)
        flat = int(np.argmax(np.where(np.isfinite(raw), raw, -np.inf)))
        i0, j0 = divmod(flat, w)
        vis = float(prob[i0, j0])
        if spec.position == "argmax":
            dx = _parabola_offset(raw[i0, j0 - 1], raw[i0, j0], raw[i0, j0 + 1]) \
                if 0 < j0 < w - 1 else 0.0
            dy = _parabola_offset(raw[i0 - 1, j0], raw[i0, j0], raw[i0 + 1, j0]) \
                if 0 < i0 < h - 1 else 0.0
            x, y = j0 + 0.5 + dx, i0 + 0.5 + dy
        else:
            if spec.window is None:
                r0, r1, c0, c1 = 0, h, 0, w
            else:
                r = spec.window
                r0, r1 = max(i0 - r, 0), min(i0 + r + 1, h)
                c0, c1 = max(j0 - r, 0), min(j0 + r + 1, w)
            wts = prob[r0:r1, c0:c1]
            total = float(wts.sum())
            if total > 0.0:
                ys = np.arange(r0, r1, dtype=np.float64) + 0.5
                xs = np.arange(c0, c1, dtype=np.float64) + 0.5
                x = float((wts.sum(axis=0) * xs).sum() / total)
                y = float((wts.sum(axis=1) * ys).sum() / total)
            else:
                x, y = j0 + 0.5, i0 + 0.5
        out[k] = (vis, x / w, y / h)
    return out


def decode_points(rows: NDArray[np.float32], spec: LandmarkOutputSpec) -> NDArray[np.float64]:
    """(N, 3) rows (visibility, u, v) with the visibility made a probability."""
    out = rows.astype(np.float64).copy()
    out[:, 0] = _to_probability(out[:, 0], spec.visibility)
    return out


class OnnxLandmarkDetector:
    """Anatomical landmarks from an ONNX model (``name = "onnx"``), a LandmarkDetector.

    One detection per branch name of the card, whatever its visibility (filter on
    ``visibility`` downstream); ``source = "model"``.
    """

    name = "onnx"

    def __init__(self, model_path: str | Path, providers: Sequence[Provider] | None = None,
                 intra_op_threads: int | None = None) -> None:
        self.model = load_onnx_model(model_path, "landmarks", providers, intra_op_threads)
        card = self.model.card
        assert isinstance(card, LandmarkCard)
        self.spec = card.output

    @property
    def names(self) -> list[str]:
        """Branch names of the model's outputs, in order."""
        return list(self.spec.names)

    def detect(self, frame: NDArray[np.uint8]) -> list[LandmarkDetection]:
        """Landmarks in the (H, W, 3) uint8 RGB frame: x, y in frame pixels (corner
        origin), visibility in [0, 1]. Raises BadFrame, or InvalidModel when the
        output's shape is not the card's."""
        frame = check_frame(frame)
        y = self.model.run(frame)
        n = len(self.spec.names)
        if self.spec.format == "points":
            if y.shape not in ((1, n, 3), (n, 3)):
                raise InvalidModel(f"landmark model {self.model.path} returned shape {y.shape}; "
                                   f"its card declares (1, {n}, 3)")
            rows = decode_points(y.reshape(n, 3), self.spec)
        else:
            if y.ndim != 4 or y.shape[:2] != (1, n):
                raise InvalidModel(f"landmark model {self.model.path} returned shape {y.shape}; "
                                   f"its card declares (1, {n}, h, w)")
            rows = decode_heatmaps(y[0], self.spec)
        h, w = frame.shape[:2]
        return [LandmarkDetection(name=name, x=float(u * w), y=float(v * h),
                                  visibility=float(vis), source="model")
                for name, (vis, u, v) in zip(self.spec.names, rows, strict=True)]
