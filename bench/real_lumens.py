"""Lumen F1 on real bronchoscope frames, against our own hand-placed labels.

    python bench/real_lumens.py --out out/bench/real-lumens

The labels (bench/labels/sdu_lumens.json: frame indices and lumen centres only, no
frames: the SDU videos carry no licence; how they were placed and revised is in the
file) are on three sets of frames of each SDU phantom video in ../shared/data/real/:
15 per video (tuning: the set the real-scope settings were first chosen on), 8 more
placed afterwards (validation: used, with tuning, to choose the level ladder and the
persistence), and 7 more placed before the detector was run on them and used to
choose nothing (test). For each video the scope's optics are calibrated from the
video itself as `breathvl camera calibrate` does (field of view, vignetting), then
the lumen detector runs on the labelled frames, untracked, once without optics (the
detector as a new user gets it) and once with them. Detections are the lumens with
no child lumen; one-to-one matching at 0.1 x min(H, W)
(breathvl.evaluation.lumen_labels); counts summed per video.

Writes OUT/real_lumens.json and OUT/real_lumens.md (the table, also printed).
With --sweep it also scores the real-scope detector, the rest as
``LumenDetector.for_scope``, on the tuning and validation sets (never on the test
set) over two grids: its two tests on openings (``max_darkness_gap`` x
``corner_fraction``) and its level ladder x ``min_persistence``: OUT/sweep.md, the
tables docs/real-scopes.md chose them on.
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
from breathvl.evaluation.lumen_labels import label_counts
from breathvl.io.optics import ScopeOptics
from breathvl.metrics.landmark_metrics import LandmarkCounts
from breathvl.perception.lumens import DEFAULT_LEVELS, LumenDetector
from breathvl.perception.optics import calibrate_from_video

LABELS = Path(__file__).parent / "labels" / "sdu_lumens.json"


def calibrate(video: Path, optics: ScopeOptics) -> tuple[ScopeOptics, float]:
    """The video's optics as `breathvl camera calibrate` estimates them (the vignetting
    from every other frame), and seconds."""
    t0 = time.perf_counter()
    calibrated, _ = calibrate_from_video(video, optics, every=2)
    return calibrated, time.perf_counter() - t0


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
            c, leaves = label_counts(frame, points, det)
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
                    help="also sweep max_darkness_gap x corner_fraction and levels x "
                         "min_persistence on the tuning and validation sets (OUT/sweep.md)")
    args = ap.parse_args()
    labels = json.loads(args.labels.read_text())
    folder = real_data_dir() / "sdu-bronchoscopy-automated"
    if not folder.is_dir():
        raise SystemExit(f"needs {folder}")
    rows, report, optics_of = [], {}, {}
    sets = (("frames", "tuning"), ("validation", "validation"), ("test", "test"))
    sums = {(key, use): LandmarkCounts() for key, _ in sets for use in (False, True)}
    for name, v in labels["videos"].items():
        video = folder / v["file"]
        optics, seconds = calibrate(video, ScopeOptics(crop=tuple(v["crop"])))
        optics_of[name] = optics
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
        sweep = sweep_table(labels, folder, optics_of)
        (args.out / "sweep.md").write_text(sweep + "\n")
        print(sweep)
    return 0


GAPS: tuple[float | None, ...] = (None, 0.10, 0.12, 0.15, 0.18, 0.22)
CORNERS = (0.0, 0.05, 0.08, 0.10)
#: Geometric ladders from 0.60: (ratio between levels, number of levels).
GEOMETRIC = ((0.8, 12), (0.75, 9), (0.75, 11), (0.7, 9))
LADDERS: dict[str, tuple[float, ...]] = {"default (0.60 ... 0.10)": DEFAULT_LEVELS} | {
    f"geometric x{r:g}, 0.60 ... {0.6 * r ** (n - 1):.2f}": tuple(0.6 * r ** k for k in range(n))
    for r, n in GEOMETRIC}
PERSISTENCES = (1, 2, 3)


def _sweep_f1(labels: dict[str, Any], folder: Path, optics: dict[str, ScopeOptics],
              **changes: Any) -> str:
    """'tuning F1 (validation F1)' of for_scope with ``changes``."""
    def detector(o: ScopeOptics, size: tuple[int, int]) -> LumenDetector:
        base = LumenDetector.for_scope(o, size)
        settings = {"levels": base.levels, "min_persistence": base.min_persistence,
                    "max_darkness_gap": base.max_darkness_gap,
                    "corner_fraction": base.corner_fraction, **changes}
        return LumenDetector(pass_through=True, min_darkness=base.min_darkness,
                             robust_percentile=base.robust_percentile, optics=o,
                             optics_size=size, **settings)
    f1 = []
    for key in ("frames", "validation"):
        total = LandmarkCounts()
        for name, v in labels["videos"].items():
            c, _ = score(folder / v["file"], v[key], optics[name], True, detector)
            total = total + c
        f1.append(total.f1)
    return f"{f1[0]:.3f} ({f1[1]:.3f})"


def sweep_table(labels: dict[str, Any], folder: Path, optics: dict[str, ScopeOptics]) -> str:
    """F1 on the tuning set (validation in brackets): per (gap, corner), then per
    (level ladder, min_persistence); ``optics``: each video's, calibrated."""
    rows = ["| gap \\ corner | " + " | ".join(f"{c:g}" for c in CORNERS) + " |",
            "|" + "---|" * (len(CORNERS) + 1)]
    for gap in GAPS:
        cells = [_sweep_f1(labels, folder, optics, max_darkness_gap=gap, corner_fraction=c)
                 for c in CORNERS]
        rows.append(f"| {'none' if gap is None else f'{gap:.2f}'} | " + " | ".join(cells) + " |")
    rows += ["", "| levels \\ min_persistence | " + " | ".join(map(str, PERSISTENCES)) + " |",
             "|" + "---|" * (len(PERSISTENCES) + 1)]
    for name, levels in LADDERS.items():
        cells = [_sweep_f1(labels, folder, optics, levels=levels, min_persistence=p)
                 for p in PERSISTENCES]
        rows.append(f"| {name} ({len(levels)} levels) | " + " | ".join(cells) + " |")
    return "\n".join(rows)


if __name__ == "__main__":
    sys.exit(main())
