"""Does the learned depth hold on real bronchoscope frames? Agreement with the shading
depth and with the dark lumens being far, on the labelled SDU frames.

    python bench/real_depth.py --out out/bench/real-depth [--depth-model M.onnx]
                               [--spaced K]

No ground-truth depth exists for the SDU phantom videos (../shared/data/real/), so
the check is self-consistency, on the frames of bench/labels/sdu_lumens.json (the 30
of the tuning set and the 16 of the validation set; with ``--spaced K``, K evenly
spaced frames per video instead: the check needs no labels) (scope view cropped,
resized to the model's 200x200): per frame, Spearman rank correlations over the
pixels of

- the learned log depth against the shading depth's (ShadingDepthEstimator with the
  default 200 px scope, the SDU videos have no intrinsics, and the vignetting
  calibrated from each video as `breathvl camera calibrate` does), and
- the learned log depth against the darkness of the frame (1 - the red channel,
  blurred): a scope's light falls off with distance, so a dark opening is far.

The target of the real-scope issue: both positive on at least 90 % of frames.
Writes OUT/real_depth.json and OUT/real_depth.md (also printed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.airway.real_sources import real_data_dir
from breathvl.evaluation.depth_agreement import depth_agreement
from breathvl.geometry import Intrinsics
from breathvl.io.video import count_frames, read_frames
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.onnx_models import OnnxDepthEstimator
from breathvl.perception.optics import estimate_vignetting
from breathvl.perception.shipped import shipped_model

LABELS = Path(__file__).parent / "labels" / "sdu_lumens.json"
SIZE = 200


def frames_of(video: Path, indices: list[int], crop: list[int]) -> list[NDArray[np.uint8]]:
    cap = cv2.VideoCapture(str(video))
    out = []
    x, y, w, h = crop
    try:
        for i in indices:
            cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            ok, bgr = cap.read()
            if not ok:
                raise SystemExit(f"{video}: cannot read frame {i}")
            rgb = cv2.cvtColor(bgr[y:y + h, x:x + w], cv2.COLOR_BGR2RGB)
            out.append(np.asarray(cv2.resize(rgb, (SIZE, SIZE), interpolation=cv2.INTER_AREA),
                                  np.uint8))
    finally:
        cap.release()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench/real-depth"))
    ap.add_argument("--depth-model", type=Path, default=None,
                    help="ONNX depth model with its card (default the shipped one)")
    ap.add_argument("--spaced", type=int, default=0, metavar="K",
                    help="K evenly spaced frames per video instead of the labelled ones")
    args = ap.parse_args()
    model = args.depth_model or shipped_model("depth")
    if model is None:
        raise SystemExit("no depth model: make models, or --depth-model")
    labels = json.loads(LABELS.read_text())
    folder = real_data_dir() / "sdu-bronchoscopy-automated"
    learned = OnnxDepthEstimator(model)
    rows, report = [], {}
    for name, v in labels["videos"].items():
        x, y, w, h = v["crop"]
        vig = estimate_vignetting(f[y:y + h, x:x + w] for k, f in
                                  enumerate(read_frames(folder / v["file"])) if k % 2 == 0)
        shading = ShadingDepthEstimator(Intrinsics.default_bronchoscope(), vignetting=vig,
                                        vignetting_size=(w, h))
        if args.spaced > 0:
            n = count_frames(folder / v["file"])
            idx = sorted({int(i) for i in np.linspace(0, n - 1, args.spaced + 2)[1:-1]})
        else:
            idx = sorted(int(i) for key in ("frames", "validation") for i in v[key])
        per = []
        for i, frame in zip(idx, frames_of(folder / v["file"], idx, v["crop"]), strict=True):
            rs, rd = depth_agreement(learned.estimate(frame), shading.estimate(frame), frame)
            per.append({"frame": i, "rho_shading": round(rs, 3), "rho_darkness": round(rd, 3)})
        report[name] = per
        for key in ("rho_shading", "rho_darkness"):
            vals = np.array([p[key] for p in per])
            rows.append(f"| {name} | {key} | {len(vals)} | {(vals > 0).mean():.0%} | "
                        f"{np.median(vals):.2f} | {vals.min():.2f} |")
    allv = {k: np.array([p[k] for per in report.values() for p in per])
            for k in ("rho_shading", "rho_darkness")}
    both = np.array([p["rho_shading"] > 0 and p["rho_darkness"] > 0
                     for per in report.values() for p in per])
    chosen = f"{args.spaced} evenly spaced per video" if args.spaced > 0 else "labelled"
    md = "\n".join([f"model: {model}", f"frames: {chosen}", "",
                    "| video | correlation of learned log depth with | frames | positive | "
                    "median | min |", "|---|---|---|---|---|---|", *rows,
                    *[f"| both | {k} | {len(a)} | {(a > 0).mean():.0%} | {np.median(a):.2f} | "
                      f"{a.min():.2f} |" for k, a in allv.items()],
                    "", f"frames with both positive: {both.sum()}/{len(both)} "
                        f"({both.mean():.0%})"])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "real_depth.json").write_text(
        json.dumps({"model": str(model), "frames": report}, indent=2) + "\n")
    (args.out / "real_depth.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
