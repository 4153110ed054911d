"""The shipped perception models on real bronchoscope video (a qualitative check).

    python bench/real_video_perception.py --out out/bench/real-video [--frames 8]

The SDU videos in ../shared/data/real/sdu-bronchoscopy-automated/ (a physical airway
phantom, no poses, no intrinsics: nothing to score against) are sampled at evenly
spaced frames; the servoing video's left half is the scope. Each frame is resized to
the 200x200 scope the models were trained for and shown next to the shading depth,
the learned depth (both as log depth, each normalized to its own 2nd-98th
percentile, dark = near) and the learned landmarks with visibility > 0.5 (name at
the point) over the lumens (circles). Writes OUT/real_video.png and
OUT/real_video.json (per frame: depth log-std, correlation of the two depth maps'
logs, landmarks found). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.airway.real_sources import real_data_dir
from breathvl.geometry import Intrinsics
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.landmarks import OnnxLandmarkDetector
from breathvl.perception.lumens import LumenDetector
from breathvl.perception.onnx_models import OnnxDepthEstimator
from breathvl.perception.shipped import shipped_model

VIDEOS = {"labelled": "DatabaseLabelled_2024-07-11_14-22-11_00_broncho.mp4",
          "servoing": "DatabaseVisualServoing_2024-09-30_13-16-32_00_frameVideo.mp4"}
SIZE = 200


def sample(path: Path, n: int, left_half: bool) -> list[tuple[int, NDArray[np.uint8]]]:
    cap = cv2.VideoCapture(str(path))
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    out = []
    for i in np.linspace(0, total - 1, n + 2)[1:-1].astype(int):
        cap.set(cv2.CAP_PROP_POS_FRAMES, int(i))
        ok, bgr = cap.read()
        if not ok:
            continue
        if left_half:
            bgr = bgr[:, : bgr.shape[1] // 2]
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        out.append((int(i), np.asarray(cv2.resize(rgb, (SIZE, SIZE),
                                                  interpolation=cv2.INTER_AREA), np.uint8)))
    cap.release()
    return out


def depth_image(depth: NDArray[np.float32]) -> NDArray[np.uint8]:
    lg = np.log(np.maximum(depth, 1e-6))
    lo, hi = np.percentile(lg, [2, 98])
    u8 = (np.clip((lg - lo) / max(hi - lo, 1e-6), 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench/real-video"))
    ap.add_argument("--frames", type=int, default=6, help="frames per video")
    args = ap.parse_args()
    folder = real_data_dir() / "sdu-bronchoscopy-automated"
    dm, lm = shipped_model("depth"), shipped_model("landmarks")
    if not folder.is_dir() or dm is None or lm is None:
        raise SystemExit(f"needs {folder} and the shipped models (make models)")
    shading = ShadingDepthEstimator(Intrinsics.default_bronchoscope())
    learned, landmarks = OnnxDepthEstimator(dm), OnnxLandmarkDetector(lm)
    rows, info = [], []
    for video, name in VIDEOS.items():
        lumens = LumenDetector()
        for idx, frame in sample(folder / name, args.frames, left_half=video == "servoing"):
            ds, dl = shading.estimate(frame), learned.estimate(frame)
            found = [d for d in landmarks.detect(frame) if d.visibility > 0.5]
            lums = lumens.detect(frame)
            canvas = frame.copy()
            for lu in lums:
                cv2.circle(canvas, (int(lu.x), int(lu.y)), 6, (80, 160, 255), 1)
            for d in found:
                cv2.circle(canvas, (int(d.x), int(d.y)), 3, (255, 255, 0), -1)
                cv2.putText(canvas, d.name, (int(d.x) + 4, int(d.y) - 4),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 0), 1)
            cv2.putText(canvas, f"{video} {idx}", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1)
            rows.append(np.hstack([frame, depth_image(ds), depth_image(dl), canvas]))
            a, b = np.log(ds).ravel(), np.log(dl).ravel()
            rec: dict[str, Any] = {
                "video": video, "frame": idx,
                "log_std": {"shading": float(a.std()), "onnx": float(b.std())},
                "log_corr_shading_onnx": float(np.corrcoef(a, b)[0, 1]),
                "lumens": len(lums),
                "landmarks": [{"name": d.name, "x": round(d.x, 1), "y": round(d.y, 1),
                               "visibility": round(d.visibility, 3)} for d in found]}
            info.append(rec)
            print(json.dumps(rec), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    header = np.zeros((16, SIZE * 4, 3), np.uint8)
    for k, t in enumerate(("frame", "shading depth", "learned depth", "landmarks, lumens")):
        cv2.putText(header, t, (k * SIZE + 4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1)
    png = args.out / "real_video.png"
    cv2.imwrite(str(png), cv2.cvtColor(np.vstack([header, *rows]), cv2.COLOR_RGB2BGR))
    (args.out / "real_video.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"-> {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
