"""``perception.md``: the Markdown tables of ``breathvl perception eval``'s
``perception.json`` (:mod:`breathvl.evaluation.perception`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from breathvl.evaluation.perception_scores import LANDMARK_THRESHOLD


def _f(v: Any) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"


def _pm(m: Mapping[str, Any], key: str) -> str:
    std = (m.get("std") or {}).get(key)
    return _f(m.get(key)) + ("" if std is None or not math.isfinite(std) else f" ± {std:.3f}")


def _ms(lat: Mapping[str, Any] | None) -> str:
    if not lat:
        return "–"
    return "/".join("–" if lat.get(k) is None else f"{lat[k]:.1f}" for k in ("p50", "p95"))


def format_perception(report: Mapping[str, Any]) -> str:
    """perception.json as Markdown: a depth table and a landmark table (mean ± std over
    cases, frames, latency p50/p95), per-case tables when there are several cases,
    and the notes."""
    cases = [Path(c).name for c in report.get("cases", [])]
    lat = report.get("latency_ms", {})
    limit = report.get("frames_limit")
    lines = ["# Perception backends", "",
             f"{len(cases)} case(s): {', '.join(cases)}"
             + ("" if limit is None else f" (first {limit} frames each)")
             + ". Frames with ground truth (has_gt) only; mean ± std over cases.", "",
             "## Depth (median-scaled z-depth)", "",
             "| Backend | AbsRel ↓ | δ<1.25 ↑ | frames | skipped | latency p50/p95 ms |",
             "|---|---|---|---|---|---|"]
    for b, m in report["depth"].items():
        lines.append(f"| {b} | {_pm(m, 'abs_rel')} | {_pm(m, 'delta1')} | {m['frames']} | "
                     f"{m['skipped_frames']} | {_ms(lat.get(f'depth/{b}'))} |")
    lines += ["", "## Landmarks", "",
              "| Backend | F1@0.1 ↑ | F1@1 ↑ | P@0.1 | R@0.1 | P@1 | R@1 | frames | "
              "latency p50/p95 ms |", "|---|---|---|---|---|---|---|---|---|"]
    for b, m in report["landmarks"].items():
        cells = " | ".join(_pm(m, k) if k.startswith("f1") else _f(m[k])
                           for k in ("f1_0.1", "f1_1", "precision_0.1", "recall_0.1",
                                     "precision_1", "recall_1"))
        lines.append(f"| {b} | {cells} | {m['frames']} | {_ms(lat.get(f'landmarks/{b}'))} |")
    if len(cases) > 1:
        lines += ["", "## Per case", "", "| Case | Backend | AbsRel | δ<1.25 | F1@0.1 | F1@1 |",
                  "|---|---|---|---|---|---|"]
        for c in report["depth"]["shading"]["per_case"]:
            for b, m in report["depth"].items():
                d = m["per_case"][c]
                lines.append(f"| {c} | depth/{b} | {_f(d['abs_rel'])} | {_f(d['delta1'])} | | |")
            for b, m in report["landmarks"].items():
                d = m["per_case"][c]
                lines.append(f"| {c} | landmarks/{b} | | | {_f(d['f1_0.1'])} | {_f(d['f1_1'])} |")
    gt = report.get("ground_truth_depth", {})
    sources = ", ".join(sorted(set(gt.values()))) or "–"
    lines += [
        "", "Notes:", "",
        f"- Depth ground truth: {sources} (z-depth, mm, undistorted pinhole view). Per "
        "frame, over pixels where ground truth and estimate are finite and > 0, the "
        "estimate is scaled by median(gt)/median(pred); AbsRel = mean |s·pred − gt|/gt, "
        "δ<1.25 = share of pixels with max(s·pred/gt, gt/(s·pred)) < 1.25. Frames without "
        "a valid pixel are skipped.",
        "- Landmarks: `lumens` are named after the branches visible from the ground-truth "
        "pose (an upper bound of the tracker's lumens); `onnx` keeps detections with "
        f"visibility > {LANDMARK_THRESHOLD}. F1@β: one-to-one by branch name, a hit within "
        "β·min(H, W) px; micro F1 per case (P, R: precision, recall).",
        "- Latency: wall time per call (`depth/<backend>`: estimate on scored frames; "
        "`landmarks/lumens`: detection and tracking on every frame; `landmarks/onnx`: "
        f"detect on scored frames); total wall time {report.get('wall_s', 0.0):.1f} s.",
        ""]
    return "\n".join(lines)
