"""The shipped depth model on a real bronchoscope: on the SDU phantom videos
(../shared/data/real, skipped without them) its depth agrees with the shading depth
and with the dark openings being far, the real-scope issue's target (at least 90 % of
frames with both rank correlations positive; bench/real_depth.py measures the same
on more frames). A model trained on the renderer's look alone fails it (7 of 30)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from breathvl.airway.real_sources import real_data_dir
from breathvl.evaluation.depth_agreement import depth_agreement
from breathvl.geometry import Intrinsics
from breathvl.io.video import read_frames
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.onnx_models import OnnxDepthEstimator
from breathvl.perception.optics import estimate_vignetting
from breathvl.perception.shipped import shipped_model

LABELS = Path(__file__).resolve().parents[2] / "bench" / "labels" / "sdu_lumens.json"
FOLDER = real_data_dir() / "sdu-bronchoscopy-automated"
SIZE = 200  # the default scope's frames, as the bench

pytestmark = pytest.mark.skipif(not FOLDER.is_dir(), reason=f"needs {FOLDER}")


def test_the_shipped_depth_agrees_with_shading_and_darkness_on_real_frames() -> None:
    model = shipped_model("depth")
    assert model is not None
    learned = OnnxDepthEstimator(model)
    both, rows = [], []
    for name, v in json.loads(LABELS.read_text())["videos"].items():
        x, y, w, h = v["crop"]
        wanted = {int(i) for i in v["frames"]}
        frames, every = {}, []
        for k, f in enumerate(read_frames(FOLDER / v["file"])):
            view = np.ascontiguousarray(f[y:y + h, x:x + w])
            if k % 4 == 0:
                every.append(view)
            if k in wanted:
                frames[k] = np.asarray(cv2.resize(view, (SIZE, SIZE),
                                                  interpolation=cv2.INTER_AREA), np.uint8)
        assert set(frames) == wanted, f"{name}: frames missing from the video"
        shading = ShadingDepthEstimator(Intrinsics.default_bronchoscope(),
                                        vignetting=estimate_vignetting(every),
                                        vignetting_size=(w, h))
        for k, frame in sorted(frames.items()):
            rs, rd = depth_agreement(learned.estimate(frame), shading.estimate(frame), frame)
            both.append(rs > 0 and rd > 0)
            rows.append(f"{name} {k}: {rs:+.2f} {rd:+.2f}")
    assert len(both) == 30
    assert np.mean(both) >= 0.9, "\n".join(rows)
