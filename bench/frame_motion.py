"""Frame-to-frame motion from the images alone (breathvl.perception.frame_motion),
measured against the ground truth of case folders (issue 26, part 2).

    python bench/frame_motion.py --cases DIR1,DIR2,... [--out out/bench/frame-motion]
                                 [--model rotation] [--depth shading|gt|none]
                                 [--set key=value ...]

For every consecutive frame pair of each case (video.mp4, camera.json,
poses_gt.tum, labels.jsonl) the estimate is compared with the ground-truth
relative rotation ``R_{k-1}^T R_k``:

* rotation error: angle of ``R_est^T R_gt``, deg; roll error: the difference of
  the twists about the optical axis, deg; pitch/yaw error: the angle between the
  estimated and the true direction of camera k's optical axis in camera k-1, deg;
* coverage: fraction of pairs with an estimate;
* quality: the errors by tercile of ``quality`` (low, mid, high) over the pairs
  with an estimate, and Spearman's rank correlation of quality with rotation error;
* roll drift: |sum of the estimated rolls - sum of the true rolls| over every
  window of 30 consecutive pairs (a pair without an estimate counts as 0 roll),
  deg, median and p90;
* advance: with a depth map (``--depth shading``: the shading estimator's relative
  depth, so only the sign and the rank correlation with the true advance mean
  anything; ``--depth gt``: the case's depth.npz, mm), the estimated advance
  against the true translation along camera k-1's optical axis;
* ms per frame: wall time of ``FrameMotionEstimator.update`` (the current
  frame's preparation and corners and the pair's fit), OpenCV on one thread, p50
  and p95: of the measuring pass itself, and (``min of R``) of each frame's
  fastest of ``--timing-repeats`` further passes over the first 150 frames of
  each case, which takes out most of what other work on a shared machine adds.

Rows: every case, then all pairs pooled; ``clean`` pairs are those whose two frames
have ground truth labels (``has_gt``), ``degraded`` the others. Writes
OUT/frame_motion.json and OUT/frame_motion.md. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from breathvl.geometry import rotation_angle
from breathvl.io.case import read_case
from breathvl.io.video import read_frames
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.frame_motion import (
    FrameMotionEstimator,
    FrameMotionSettings,
    swing_twist,
)
from breathvl.thread_pools import limit_thread_pools

WINDOW = 30


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def run_case(path: Path, settings: FrameMotionSettings, depth_mode: str) -> dict[str, Any]:
    """Per-pair records of one case."""
    case = read_case(path)
    k = case.intrinsics
    est = FrameMotionEstimator(k, settings)
    shading = ShadingDepthEstimator(k) if depth_mode == "shading" else None
    gt_depth = None
    if depth_mode == "gt":
        gt_depth = np.load(path / "depth.npz")["depth"]
    pairs: list[dict[str, Any]] = []
    times: list[float] = []
    for f, frame in enumerate(read_frames(case.video_path)):
        if f >= len(case.poses_gt):
            break
        depth = None
        if shading is not None:
            depth = shading.estimate(frame)
        elif gt_depth is not None:
            depth = gt_depth[f].astype(np.float32)
        t0 = time.perf_counter()
        m = est.update(frame, depth)
        times.append(1000.0 * (time.perf_counter() - t0))
        if f == 0:
            continue
        p0, p1 = case.poses_gt[f - 1], case.poses_gt[f]
        r_gt = p0.rotation.T @ p1.rotation
        roll_gt, _, heading_gt = swing_twist(r_gt)
        t_gt = p0.rotation.T @ (p1.position - p0.position)
        rec: dict[str, Any] = {
            "frame": f, "clean": bool(case.labels[f - 1].has_gt and case.labels[f].has_gt),
            "roll_gt": roll_gt, "heading_gt": heading_gt, "advance_gt": float(t_gt[2]),
            "ok": m is not None}
        if m is not None:
            d_est, d_gt = m.rotation[:, 2], r_gt[:, 2]
            rec.update({
                "rot_err": float(np.degrees(rotation_angle(m.rotation, r_gt))),
                "roll": m.roll_rad,
                "roll_err": float(np.degrees(abs(_wrap(np.array(m.roll_rad - roll_gt))))),
                "py_err": float(np.degrees(np.arccos(np.clip(d_est @ d_gt, -1.0, 1.0)))),
                "quality": m.quality, "inliers": m.inliers, "tracks": m.tracks,
                "residual_px": m.residual_px, "advance": m.advance_mm})
        pairs.append(rec)
    return {"case": path.name, "pairs": pairs, "ms": times[1:]}


def time_case(path: Path, settings: FrameMotionSettings, repeats: int,
              frames: int = 150) -> list[float]:
    """Each frame's fastest ``update`` (ms) over ``repeats`` passes over the first
    ``frames`` frames (no depth map)."""
    case = read_case(path)
    video = [f for _, f in zip(range(frames), read_frames(case.video_path), strict=False)]
    best = np.full(len(video), np.inf)
    for _ in range(repeats):
        est = FrameMotionEstimator(case.intrinsics, settings)
        for i, frame in enumerate(video):
            t0 = time.perf_counter()
            est.update(frame)
            best[i] = min(best[i], 1000.0 * (time.perf_counter() - t0))
    return [float(x) for x in best[1:]]


def _pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def _drift(pairs: list[dict[str, Any]]) -> list[float]:
    est = np.array([p["roll"] if p["ok"] else 0.0 for p in pairs])
    gt = np.array([p["roll_gt"] for p in pairs])
    if len(est) < WINDOW:
        return []
    ce = np.concatenate([[0.0], np.cumsum(est)])
    cg = np.concatenate([[0.0], np.cumsum(gt)])
    d = (ce[WINDOW:] - ce[:-WINDOW]) - (cg[WINDOW:] - cg[:-WINDOW])
    return [float(x) for x in np.degrees(np.abs(d))]


def _spearman(a: list[float], b: list[float]) -> float | None:
    if len(a) < 3:
        return None
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def summarize(pairs: list[dict[str, Any]], drift: list[float], ms: list[float],
              ms_min: list[float] | None = None) -> dict[str, Any]:
    """The metrics of a set of pairs (drift windows and timings given)."""
    got = [p for p in pairs if p["ok"]]
    out: dict[str, Any] = {"pairs": len(pairs), "estimated": len(got),
                           "coverage": len(got) / len(pairs) if pairs else None}
    for key in ("rot_err", "roll_err", "py_err"):
        v = [p[key] for p in got]
        out[key] = {"median": _pct(v, 50), "p90": _pct(v, 90), "mean":
                    float(np.mean(v)) if v else None}
    if len(got) >= 3:
        order = sorted(got, key=lambda p: p["quality"])
        thirds = np.array_split(np.arange(len(order)), 3)
        out["terciles"] = [{
            "quality": [order[i[0]]["quality"], order[i[-1]]["quality"]],
            "rot_err_median": float(np.median([order[j]["rot_err"] for j in i])),
            "rot_err_p90": float(np.percentile([order[j]["rot_err"] for j in i], 90)),
            "roll_err_median": float(np.median([order[j]["roll_err"] for j in i])),
        } for i in thirds]
        out["spearman_quality_rot_err"] = _spearman([p["quality"] for p in got],
                                                    [p["rot_err"] for p in got])
    adv = [(p["advance"], p["advance_gt"]) for p in got if p.get("advance") is not None]
    if len(adv) >= 3:
        a = np.array(adv)
        moving = np.abs(a[:, 1]) > 0.2
        out["advance"] = {
            "pairs": len(a),
            "sign_agreement_moving": float(np.mean(np.sign(a[moving, 0]) ==
                                                   np.sign(a[moving, 1]))) if moving.any()
            else None,
            "spearman": _spearman(list(a[:, 0]), list(a[:, 1])),
            "median_ratio_moving": float(np.median(a[moving, 0] / a[moving, 1]))
            if moving.any() else None,
            "median_abs_err_mm": float(np.median(np.abs(a[:, 0] - a[:, 1]))),
        }
    out["drift30_deg"] = {"median": _pct(drift, 50), "p90": _pct(drift, 90)}
    out["ms"] = {"p50": _pct(ms, 50), "p95": _pct(ms, 95)}
    out["ms_min"] = {"p50": _pct(ms_min or [], 50), "p95": _pct(ms_min or [], 95)}
    return out


def _f(v: Any, d: int = 2) -> str:
    return "-" if v is None else f"{v:.{d}f}"


def markdown(rows: list[tuple[str, dict[str, Any]]], header: str) -> str:
    lines = [header, "",
             "| case | pairs | coverage | rot err ° med / p90 | roll err ° med / p90 "
             "| pitch/yaw err ° med / p90 | roll drift 30 ° med / p90 "
             "| rot err ° med by quality tercile (low / mid / high) | ρ(q, err) "
             "| ms p50 / p95 | ms p50 / p95, min of R |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in rows:
        t = s.get("terciles")
        terc = " / ".join(_f(x["rot_err_median"]) for x in t) if t else "-"
        lines.append(
            f"| {name} | {s['pairs']} | {_f(s['coverage'], 3)} "
            f"| {_f(s['rot_err']['median'])} / {_f(s['rot_err']['p90'])} "
            f"| {_f(s['roll_err']['median'])} / {_f(s['roll_err']['p90'])} "
            f"| {_f(s['py_err']['median'])} / {_f(s['py_err']['p90'])} "
            f"| {_f(s['drift30_deg']['median'], 1)} / {_f(s['drift30_deg']['p90'], 1)} "
            f"| {terc} | {_f(s.get('spearman_quality_rot_err'))} "
            f"| {_f(s['ms']['p50'])} / {_f(s['ms']['p95'])} "
            f"| {_f(s['ms_min']['p50'])} / {_f(s['ms_min']['p95'])} |")
    return "\n".join(lines) + "\n"


def _parse_set(items: list[str]) -> dict[str, Any]:
    fields = {f.name: f for f in dataclasses.fields(FrameMotionSettings)}
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in fields:
            raise SystemExit(f"--set {item}: no setting {key!r} ({', '.join(fields)})")
        kind = type(getattr(FrameMotionSettings(), key))
        if kind is bool:
            if value not in ("true", "false", "True", "False", "1", "0"):
                raise SystemExit(f"--set {item}: {key} is true or false")
            out[key] = value in ("true", "True", "1")
        else:
            out[key] = kind(value)
    return out


def main() -> int:
    limit_thread_pools()  # one BLAS and one OpenCV thread, as the breathvl command
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", required=True, help="comma-separated case folders")
    ap.add_argument("--out", type=Path, default=Path("out/bench/frame-motion"))
    ap.add_argument("--model", default=None, help="FrameMotionSettings.model")
    ap.add_argument("--depth", choices=("shading", "gt", "none"), default="shading",
                    help="depth map given with each frame (for the advance only)")
    ap.add_argument("--set", nargs="*", default=[], help="other settings, key=value")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads")
    ap.add_argument("--timing-repeats", type=int, default=3,
                    help="passes of the timing run (0: none)")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    over = _parse_set(args.set)
    if args.model:
        over["model"] = args.model
    settings = FrameMotionSettings(**over)
    cases = [Path(c) for c in args.cases.split(",") if c]
    results = []
    for c in cases:
        t0 = time.perf_counter()
        r = run_case(c, settings, args.depth)
        r["ms_min"] = time_case(c, settings, args.timing_repeats) if args.timing_repeats else []
        results.append(r)
        print(f"{c.name}: {len(r['pairs'])} pairs, {time.perf_counter() - t0:.1f} s",
              flush=True)
    rows: list[tuple[str, dict[str, Any]]] = []
    drift_all: list[float] = []
    for r in results:
        drift = _drift(r["pairs"])
        drift_all += drift
        rows.append((r["case"], summarize(r["pairs"], drift, r["ms"], r["ms_min"])))
    pooled = [p for r in results for p in r["pairs"]]
    ms_all = [t for r in results for t in r["ms"]]
    ms_min_all = [t for r in results for t in r["ms_min"]]
    rows.append(("all", summarize(pooled, drift_all, ms_all, ms_min_all)))
    rows.append(("all, clean pairs", summarize([p for p in pooled if p["clean"]], [], [])))
    rows.append(("all, degraded pairs",
                 summarize([p for p in pooled if not p["clean"]], [], [])))
    args.out.mkdir(parents=True, exist_ok=True)
    machine = f"{platform.node()} ({platform.processor() or platform.machine()}), " \
              f"OpenCV {cv2.__version__} on {args.threads} thread(s)"
    doc = {"settings": dataclasses.asdict(settings), "depth": args.depth,
           "timing_repeats": args.timing_repeats,
           "cases": [str(c) for c in cases], "machine": machine,
           "rows": {name: s for name, s in rows},
           "pairs": {r["case"]: r["pairs"] for r in results}}
    (args.out / "frame_motion.json").write_text(json.dumps(doc, indent=1) + "\n")
    header = (f"Frame motion, model `{settings.model}`, depth `{args.depth}`; "
              f"{machine}; min of R = {args.timing_repeats}.")
    md = markdown(rows, header)
    adv = rows[-3][1].get("advance")
    if adv:
        md += (f"\nAdvance ({args.depth} depth, {adv['pairs']} pairs): sign agrees on "
               f"{_f(adv['sign_agreement_moving'], 3)} of the pairs moving > 0.2 mm; "
               f"Spearman ρ with the true advance {_f(adv['spearman'])}; median ratio "
               f"estimate/truth {_f(adv['median_ratio_moving'])}; median |error| "
               f"{_f(adv['median_abs_err_mm'])} (depth units).\n")
    (args.out / "frame_motion.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
