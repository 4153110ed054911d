"""The lumen detector on a real bronchoscope: on the SDU phantom videos
(../shared/data/real, skipped without them) `LumenDetector.for_scope`, with the
field of view and vignetting estimated from each video as `breathvl camera calibrate`
does, finds the openings placed by hand in bench/labels/sdu_lumens.json, the
real-scope issue's target (F1 at 0.1 x min(H, W) of at least 0.9 over all labelled
frames; bench/real_lumens.py gives the figures per set). The detector a new user
gets without the scope's optics is far below it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from breathvl.airway.real_sources import real_data_dir
from breathvl.evaluation.lumen_labels import label_counts
from breathvl.io.optics import ScopeOptics
from breathvl.metrics.landmark_metrics import LandmarkCounts
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.optics import calibrate_from_video, cropped_frames

LABELS = Path(__file__).resolve().parents[2] / "bench" / "labels" / "sdu_lumens.json"
FOLDER = real_data_dir() / "sdu-bronchoscopy-automated"
SETS = ("frames", "validation", "test")

pytestmark = pytest.mark.skipif(not FOLDER.is_dir(), reason=f"needs {FOLDER}")


def test_the_real_scope_detector_finds_the_labelled_openings() -> None:
    scope, plain = LandmarkCounts(), LandmarkCounts()
    rows = []
    for name, v in json.loads(LABELS.read_text())["videos"].items():
        crop = ScopeOptics(crop=tuple(v["crop"]))
        points = {int(i): p for key in SETS for i, p in v[key].items()}
        optics, _ = calibrate_from_video(FOLDER / v["file"], crop, every=2)
        wanted = {k: f for k, f in enumerate(cropped_frames(FOLDER / v["file"], crop))
                  if k in points}
        assert set(wanted) == set(points), f"{name}: labelled frames missing from the video"
        for k, frame in sorted(wanted.items()):
            h, w = frame.shape[:2]
            c, found = label_counts(frame, points[k], LumenDetector.for_scope(optics, (w, h)))
            scope = scope + c
            plain = plain + label_counts(frame, points[k], LumenDetector())[0]
            rows.append(f"{name} {k}: tp {c.tp} fp {c.fp} fn {c.fn} "
                        f"{[(round(lu.x), round(lu.y)) for lu in found]}")
    assert scope.tp + scope.fn == 100  # every opening labelled in the three sets
    assert scope.f1 >= 0.9, "\n".join(rows)
    assert plain.f1 < 0.7, f"the plain detector: F1 {plain.f1:.3f}"
