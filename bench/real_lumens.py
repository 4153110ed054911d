"""Lumen F1 on real bronchoscope frames, against our own hand-placed labels.

    python bench/real_lumens.py --out out/bench/real-lumens

The labels (bench/labels/sdu_lumens.json: frame indices and lumen centres only, no
frames: the SDU videos carry no licence; how they were placed is in the file) are
on 15 frames of each SDU phantom video in ../shared/data/real/ (the set the real-scope
settings were chosen on) and on 8 more per video placed afterwards and never used to
choose them (the validation set). For each video the
scope's optics are calibrated from the video itself as `breathvl camera calibrate`
does (field of view, vignetting), then the lumen detector runs on the labelled
frames, untracked, once without optics (the detector as a new user gets it) and once
with them. Detections are the lumens with no child lumen; one-to-one matching
(breathvl.metrics.landmark_metrics) at 0.1 x min(H, W); counts summed per video.

Writes OUT/real_lumens.json and OUT/real_lumens.md (the table, also printed).
With --sweep it also scores the real-scope detector over a grid of its two tests on
openings (``max_darkness_gap`` x ``corner_fraction``, the rest as
``LumenDetector.for_scope``) on both label sets: OUT/sweep.md, the table
docs/real-scopes.md chose them on (by the tuning set).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from breathvl.airway.real_sources import real_data_dir
from breathvl.io.optics import ScopeOptics
from breathvl.io.video import read_frames
from breathvl.metrics.landmark_metrics import LandmarkCounts, match_landmarks
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.optics import estimate_fov, estimate_vignetting
from breathvl.perception.perceive import leaf_lumens

LABELS = Path(__file__).parent / "labels" / "sdu_lumens.json"


def calibrate(video: Path, optics: ScopeOptics) -> tuple[ScopeOptics, float]:
    """The video's optics as `breathvl camera calibrate` estimates them, and seconds."""
    t0 = time.perf_counter()
    fov, _ = estimate_fov(optics.cropped(f) for f in read_frames(video))
    vig = estimate_vignetting((optics.cropped(f) for i, f in enumerate(read_frames(video))
                               if i % 2 == 0), fov)
    return ScopeOptics(crop=optics.crop, fov=fov, vignetting=vig), time.perf_counter() - t0


def score(video: Path, frames: dict[str, list[list[float]]], optics: ScopeOptics,
          use_optics: bool, detector: Callable[[ScopeOptics, tuple[int, int]], LumenDetector]
          = LumenDetector.for_scope) -> tuple[LandmarkCounts, list[dict[str, Any]]]:
    cap = cv2.VideoCapture(str(video))
    total, per_frame = LandmarkCounts(), []
    try:
        for index, points in sorted(frames.items(), key=lambda kv: int(kv[0])):
            cap.set(cv2.CAP_PROP_POS_FRAMES, int(index))
            ok, bgr = cap.read()
            if not ok:
                raise SystemExit(f"{video}: cannot read frame {index}")
            frame = optics.cropped(np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.uint8))
            h, w = frame.shape[:2]
            det = detector(optics, (w, h)) if use_optics else LumenDetector()
            leaves = leaf_lumens(det.detect_regions(frame))
            c = match_landmarks([("lumen", x, y) for x, y in points],
                                [("lumen", lu.x, lu.y) for lu in leaves], 0.1 * min(h, w))
            total = total + c
            per_frame.append({"frame": int(index), "tp": c.tp, "fp": c.fp, "fn": c.fn,
                              "found": [[round(lu.x, 1), round(lu.y, 1)] for lu in leaves]})
    finally:
        cap.release()
    return total, per_frame


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench/real-lumens"))
    ap.add_argument("--labels", type=Path, default=LABELS)
    ap.add_argument("--sweep", action="store_true",
                    help="also sweep max_darkness_gap x corner_fraction (OUT/sweep.md)")
    args = ap.parse_args()
    labels = json.loads(args.labels.read_text())
    folder = real_data_dir() / "sdu-bronchoscopy-automated"
    if not folder.is_dir():
        raise SystemExit(f"needs {folder}")
    rows, report = [], {}
    sets = (("frames", "tuning"), ("validation", "validation"))
    sums = {(key, use): LandmarkCounts() for key, _ in sets for use in (False, True)}
    for name, v in labels["videos"].items():
        video = folder / v["file"]
        optics, seconds = calibrate(video, ScopeOptics(crop=tuple(v["crop"])))
        entry: dict[str, Any] = {"optics": optics.to_dict(), "calibrate_s": round(seconds, 2)}
        for key, set_name in sets:
            for use in (False, True):
                c, per_frame = score(video, v[key], optics, use)
                sums[(key, use)] = sums[(key, use)] + c
                entry[f"{set_name}_{'with' if use else 'without'}_optics"] = {
                    "tp": c.tp, "fp": c.fp, "fn": c.fn, "f1": round(c.f1, 3),
                    "precision": round(c.precision, 3), "recall": round(c.recall, 3),
                    "frames": per_frame}
                rows.append(f"| {set_name} | {name} | {'for_scope, calibrated' if use else 'default'}"
                            f" | {len(v[key])} | {c.tp} | {c.fp} | {c.fn} | {c.precision:.3f} | "
                            f"{c.recall:.3f} | {c.f1:.3f} |")
        report[name] = entry
    for key, set_name in sets:
        for use in (False, True):
            c = sums[(key, use)]
            n = sum(len(v[key]) for v in labels["videos"].values())
            rows.append(f"| {set_name} | both | {'for_scope, calibrated' if use else 'default'} | "
                        f"{n} | {c.tp} | {c.fp} | {c.fn} | {c.precision:.3f} | {c.recall:.3f} | "
                        f"{c.f1:.3f} |")
    md = "\n".join(["| labels | video | detector | frames | TP | FP | FN | precision | recall "
                    "| F1@0.1 |", "|---|---|---|---|---|---|---|---|---|---|", *rows])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "real_lumens.json").write_text(json.dumps(report, indent=2) + "\n")
    (args.out / "real_lumens.md").write_text(md + "\n")
    print(md)
    if args.sweep:
        sweep = sweep_table(labels, folder)
        (args.out / "sweep.md").write_text(sweep + "\n")
        print(sweep)
    return 0


GAPS: tuple[float | None, ...] = (None, 0.10, 0.12, 0.15, 0.18, 0.22)
CORNERS = (0.0, 0.05, 0.08, 0.10)


def sweep_table(labels: dict[str, Any], folder: Path) -> str:
    """F1 on the tuning set (validation in brackets) per (gap, corner)."""
    optics = {name: calibrate(folder / v["file"], ScopeOptics(crop=tuple(v["crop"])))[0]
              for name, v in labels["videos"].items()}
    rows = []
    for gap in GAPS:
        cells = []
        for corner in CORNERS:
            def detector(o: ScopeOptics, size: tuple[int, int], gap: float | None = gap,
                         corner: float = corner) -> LumenDetector:
                base = LumenDetector.for_scope(o, size)
                return LumenDetector(pass_through=True, min_darkness=base.min_darkness,
                                     robust_percentile=base.robust_percentile,
                                     max_darkness_gap=gap, corner_fraction=corner,
                                     optics=o, optics_size=size)
            f1 = []
            for key in ("frames", "validation"):
                total = LandmarkCounts()
                for name, v in labels["videos"].items():
                    c, _ = score(folder / v["file"], v[key], optics[name], True, detector)
                    total = total + c
                f1.append(total.f1)
            cells.append(f"{f1[0]:.3f} ({f1[1]:.3f})")
        rows.append(f"| {'none' if gap is None else f'{gap:.2f}'} | " + " | ".join(cells) + " |")
    head = "| gap \\ corner | " + " | ".join(f"{c:g}" for c in CORNERS) + " |"
    return "\n".join([head, "|" + "---|" * (len(CORNERS) + 1), *rows])


if __name__ == "__main__":
    sys.exit(main())
