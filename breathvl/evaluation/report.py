"""Self-contained HTML reports of a case (ground truth only) or of a result.

The page holds PNG plots drawn with matplotlib (Agg backend) embedded as base64, so
the single ``report.html`` file can be mailed or archived. Anything the page cannot
show (no airway map, no video, no offscreen renderer) is replaced by a one-line note
saying why; the report itself never fails for it.
"""

from __future__ import annotations

import base64
import html
import io
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.io import load_case_map
from breathvl.errors import BreathVLError
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import Case, FrameEstimate, Result
from breathvl.metrics.evaluate import match_frames, metric_rows, trajectory_errors

log = logging.getLogger(__name__)

N_SAMPLE_FRAMES = 6
MAX_MESH_POINTS = 4000
GT_COLOR = "#1b9e77"
EST_COLOR = "#d95f02"

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 0;
       background: #f4f5f7; color: #222; }
header { background: #23395d; color: #fff; padding: 18px 32px; }
header h1 { margin: 0; font-size: 22px; } header p { margin: 4px 0 0; opacity: .8; }
main { max-width: 1200px; margin: 0 auto; padding: 16px 32px 48px; }
section { background: #fff; border-radius: 6px; box-shadow: 0 1px 3px rgba(0,0,0,.12);
          padding: 14px 20px; margin: 18px 0; }
h2 { font-size: 17px; margin: 4px 0 12px; color: #23395d; }
table { border-collapse: collapse; font-size: 14px; }
td, th { padding: 4px 14px 4px 0; text-align: left; border-bottom: 1px solid #e6e6e6; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; height: auto; }
.note { background: #fff6e0; border-left: 4px solid #e0a800; padding: 6px 10px;
        margin: 8px 0; font-size: 14px; }
.caption { font-size: 13px; color: #555; }
"""


# ---- loading, degrading gracefully -------------------------------------------------
def _load_map(case: Case) -> tuple[Any | None, str | None]:
    try:
        return load_case_map(case), None
    except (BreathVLError, OSError) as e:
        return None, f"airway map not shown: {e}"


def _read_frames(video_path: Path, indices: Sequence[int]) -> tuple[dict[int, NDArray[np.uint8]],
                                                                      str | None]:
    """RGB frames at ``indices`` (read sequentially: seeking in mp4 is not exact)."""
    if not video_path.is_file():
        return {}, f"video frames not shown: {video_path} does not exist"
    try:
        import cv2
    except ImportError as e:
        return {}, f"video frames not shown: OpenCV is not importable ({e})"
    cap = cv2.VideoCapture(str(video_path))
    if not cap.isOpened():
        return {}, f"video frames not shown: cannot open {video_path}"
    wanted = set(indices)
    out: dict[int, NDArray[np.uint8]] = {}
    i = 0
    try:
        while wanted and i <= max(wanted):
            ok, bgr = cap.read()
            if not ok:
                break
            if i in wanted:
                out[i] = np.ascontiguousarray(bgr[:, :, ::-1], dtype=np.uint8)
                wanted.discard(i)
            i += 1
    finally:
        cap.release()
    note = None
    if wanted:
        note = (f"the video has only {i} readable frames; frame(s) "
                f"{', '.join(str(j) for j in sorted(wanted))} not shown")
    return out, note


def _virtual_views(amap: Any | None, intrinsics: Intrinsics,
                   poses: Sequence[Pose | None]) -> tuple[list[NDArray[np.uint8] | None] | None,
                                                         str | None]:
    """Views rendered from the mesh at ``poses``, or None and the reason."""
    if amap is None:
        return None, "virtual views not shown: no airway map"
    try:
        from breathvl.sim.render import BronchoscopeRenderer

        renderer = BronchoscopeRenderer(amap.mesh, intrinsics)
        try:
            views = [None if p is None else np.asarray(renderer.render(p).rgb) for p in poses]
        finally:
            close = getattr(renderer, "close", None)
            if callable(close):
                close()
        return views, None
    except ImportError as e:
        return None, f"virtual views not shown: the renderer is not available ({e})"
    except BreathVLError as e:  # RenderingUnavailable and friends
        return None, f"virtual views not shown: {e}"


# ---- plots -------------------------------------------------------------------------
def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _branch_colors(names: Sequence[str]) -> dict[str, Any]:
    plt = _pyplot()
    cmap = plt.get_cmap("tab20")
    return {n: cmap(i % 20) for i, n in enumerate(names)}


def _ordered_branches(amap: Any | None, *lists: Sequence[str | None]) -> list[str]:
    seen: list[str] = list(amap.tree.names) if amap is not None else []
    present = {b for lst in lists for b in lst if b is not None}
    ordered = [b for b in seen if b in present]
    ordered += sorted(present - set(ordered))
    return ordered


def _trajectory_plot(amap: Any | None, gt: NDArray[np.float64],
                     est: NDArray[np.float64] | None) -> str:
    """Coronal (x–z) and sagittal (y–z) views of the trajectories over the airway."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.6))
    views = (("coronal (x–z)", 0, 2), ("sagittal (y–z)", 1, 2))
    verts = None
    if amap is not None:
        v = np.asarray(amap.mesh.vertices)
        if len(v) > MAX_MESH_POINTS:
            v = v[np.random.default_rng(0).choice(len(v), MAX_MESH_POINTS, replace=False)]
        verts = v
    for ax, (title, a, b) in zip(axes, views, strict=True):
        if verts is not None:
            ax.scatter(verts[:, a], verts[:, b], s=1, c="#c8ccd4", alpha=0.35, lw=0,
                       label="airway surface")
        if amap is not None:
            for k, br in enumerate(amap.tree):
                ax.plot(br.points[:, a], br.points[:, b], color="#6b7280", lw=1.0,
                        label="centerline" if k == 0 else None)
        ax.plot(gt[:, a], gt[:, b], color=GT_COLOR, lw=2, label="ground truth")
        ax.scatter(gt[:1, a], gt[:1, b], color=GT_COLOR, s=30, marker="o", zorder=5)
        if est is not None and len(est):
            ax.plot(est[:, a], est[:, b], color=EST_COLOR, lw=1.5, label="estimate")
            ax.scatter(est[:1, a], est[:1, b], color=EST_COLOR, s=30, marker="o", zorder=5)
        ax.set_title(title)
        ax.set_xlabel("xyz"[a] + " (mm)")
        ax.set_ylabel("xyz"[b] + " (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.25)
    axes[0].legend(loc="best", fontsize=8, markerscale=4)
    fig.tight_layout()
    return _png(fig)


def _error_plot(times: NDArray[np.float64], trans: NDArray[np.float64],
                rot: NDArray[np.float64], branches: Sequence[str | None],
                colors: dict[str, Any]) -> str:
    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 5.6), sharex=True)
    for name, col in colors.items():
        m = np.array([b == name for b in branches], dtype=bool)
        if m.any():
            ax1.scatter(times[m], trans[m], s=9, color=col, label=name)
            ax2.scatter(times[m], rot[m], s=9, color=col)
    other = np.array([b is None for b in branches], dtype=bool)
    if other.any():
        ax1.scatter(times[other], trans[other], s=9, color="#999", label="(no branch)")
        ax2.scatter(times[other], rot[other], s=9, color="#999")
    missing = np.isnan(trans)
    if missing.any():
        for t in times[missing]:
            ax1.axvline(t, color="#e11d48", alpha=0.08, lw=2)
    for thr, style in ((5.0, "--"), (10.0, ":")):
        ax1.axhline(thr, color="#333", ls=style, lw=1, label=f"{thr:g} mm")
    ax1.set_ylabel("translation error (mm)")
    ax2.set_ylabel("rotation error (deg)")
    ax2.set_xlabel("time (s)")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.25)
    ax1.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, ncol=1 + len(colors) // 18)
    fig.tight_layout()
    return _png(fig)


def _branch_timeline(times: NDArray[np.float64], gt: Sequence[str | None],
                     pred: Sequence[str | None] | None, order: Sequence[str]) -> str:
    plt = _pyplot()
    ypos = {n: i for i, n in enumerate(order)}
    fig, ax = plt.subplots(figsize=(11, max(2.6, 0.26 * len(order) + 1.2)))
    g = np.array([ypos[b] if b is not None else np.nan for b in gt], dtype=float)
    ax.scatter(times, g, s=14, color=GT_COLOR, marker="s", label="ground truth")
    if pred is not None:
        p = np.array([ypos[b] if b is not None and b in ypos else np.nan for b in pred],
                     dtype=float)
        ax.scatter(times, p, s=10, color=EST_COLOR, marker="x", label="predicted")
    ax.set_yticks(range(len(order)), list(order), fontsize=8)
    ax.set_ylim(-0.8, max(len(order) - 0.2, 0.8))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("branch")
    ax.grid(alpha=0.25)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    return _png(fig)


def _degradation_timeline(times: NDArray[np.float64], case: Case) -> str:
    plt = _pyplot()
    kinds = sorted({d for lab in case.labels for d in lab.degradations})
    rows = ["no ground truth", *kinds]
    fig, ax = plt.subplots(figsize=(11, 0.32 * len(rows) + 1.4))
    dt = 1.0 / case.fps
    for r, kind in enumerate(rows):
        on = np.array([(not lab.has_gt) if r == 0 else (kind in lab.degradations)
                       for lab in case.labels], dtype=bool)
        spans = [(float(times[i]), dt) for i in np.flatnonzero(on)]
        if spans:
            ax.broken_barh(spans, (r - 0.35, 0.7), color="#b91c1c" if r == 0 else "#2563eb")
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.set_xlim(float(times[0]) if len(times) else 0.0,
                float(times[-1]) + dt if len(times) else 1.0)
    ax.invert_yaxis()
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.25, axis="x")
    fig.tight_layout()
    return _png(fig)


def _draw_landmarks(ax: Any, lms: Sequence[Any], color: str, marker: str) -> None:
    for lm in lms:
        if marker == "o":
            ax.scatter([lm.x], [lm.y], s=40, facecolors="none", edgecolors=color, marker="o",
                       linewidths=1.5)
        else:
            ax.scatter([lm.x], [lm.y], s=40, color=color, marker=marker, linewidths=1.5)
        ax.annotate(lm.name, (lm.x, lm.y), xytext=(4, -4), textcoords="offset points",
                    color=color, fontsize=7, weight="bold")


def _frames_plot(case: Case, indices: Sequence[int], frames: dict[int, NDArray[np.uint8]],
                 records: Sequence[FrameEstimate | None] | None,
                 views: Sequence[NDArray[np.uint8] | None] | None) -> str:
    plt = _pyplot()
    nrow = 2 if views is not None else 1
    ncol = len(indices)
    fig, axes = plt.subplots(nrow, ncol, figsize=(2.2 * ncol, 2.4 * nrow + 0.3), squeeze=False)
    w, h = case.intrinsics.width, case.intrinsics.height
    for c, i in enumerate(indices):
        ax = axes[0, c]
        lab = case.labels[i]
        img = frames.get(i)
        if img is not None:
            ax.imshow(img, extent=(0, img.shape[1], img.shape[0], 0))
        else:
            ax.imshow(np.full((h, w, 3), 235, np.uint8), extent=(0, w, h, 0))
            ax.text(w / 2, h / 2, "no frame", ha="center", va="center", color="#666")
        _draw_landmarks(ax, lab.landmarks, "#22c55e", "o")
        rec = records[i] if records is not None else None
        if rec is not None:
            _draw_landmarks(ax, rec.landmarks, "#f97316", "x")
        title = f"frame {i}\n{lab.branch or '—'}" + ("" if lab.has_gt else " (no GT)")
        if records is not None:
            title += f" / {rec.branch if rec is not None and rec.branch else '—'}"
        ax.set_title(title, fontsize=8)
        if views is not None:
            ax2 = axes[1, c]
            v = views[c]
            if v is not None:
                ax2.imshow(v)
            else:
                ax2.imshow(np.full((h, w, 3), 235, np.uint8))
                ax2.text(w / 2, h / 2, "no estimate", ha="center", va="center", color="#666")
            ax2.set_title("virtual view at estimate", fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return _png(fig)


def _sample_indices(n: int, k: int = N_SAMPLE_FRAMES) -> list[int]:
    if n <= 0:
        return []
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, min(k, n))})


# ---- the page ----------------------------------------------------------------------
def _section(title: str, body: str) -> str:
    return f"<section><h2>{html.escape(title)}</h2>\n{body}\n</section>"


def _img(uri: str, alt: str) -> str:
    return f'<img src="{uri}" alt="{html.escape(alt)}">'


def _notes(notes: Sequence[str | None]) -> str:
    return "".join(f'<div class="note">{html.escape(n)}</div>' for n in notes if n)


def _metrics_table(metrics: dict[str, Any]) -> str:
    rows = "".join(f"<tr><td>{html.escape(a)}</td><td class=\"num\">{html.escape(b)}</td></tr>"
                   for a, b in metric_rows(metrics))
    out = f"<table><tr><th>metric</th><th>value</th></tr>{rows}</table>"
    per = metrics.get("branch_per_class")
    if isinstance(per, dict) and per:
        body = "".join(
            f"<tr><td>{html.escape(n)}</td><td class=\"num\">{c['support']}</td>"
            f"<td class=\"num\">{c['tp']}</td><td class=\"num\">{c['fp']}</td>"
            f"<td class=\"num\">{c['fn']}</td><td class=\"num\">{c['precision']:.3f}</td>"
            f"<td class=\"num\">{c['recall']:.3f}</td><td class=\"num\">{c['f1']:.3f}</td></tr>"
            for n, c in per.items())
        out += ("<h2>per branch</h2><table><tr><th>branch</th><th>support</th><th>TP</th>"
                "<th>FP</th><th>FN</th><th>precision</th><th>recall</th><th>F1</th></tr>"
                f"{body}</table>")
    return out


def _page(title: str, subtitle: str, sections: Sequence[str]) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
            f"<header><h1>{html.escape(title)}</h1><p>{html.escape(subtitle)}</p></header>"
            f"<main>{''.join(sections)}</main></body></html>\n")


def _write(out_path: str | Path, text: str) -> Path:
    p = Path(out_path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text, encoding="utf-8")
    return p


def write_report(case: Case, result: Result, metrics: dict[str, Any],
                 out_path: str | Path) -> Path:
    """Write the HTML report of ``result`` against ``case`` and return its path.

    Sections: metrics table (and per-branch counts), estimated and ground-truth
    trajectories over the airway (coronal x–z and sagittal y–z), translation and
    rotation error over time coloured by ground-truth branch (5 and 10 mm lines),
    branch timeline (ground truth vs predicted), and sample frames with ground-truth
    (green circles) and predicted (orange crosses) landmarks next to the virtual view
    rendered at the estimated pose.

    Args:
        metrics: the dict of :func:`breathvl.metrics.evaluate.evaluate`.
        out_path: the ``.html`` file to write (parent folders are created).
    Raises:
        InvalidCase: the result does not match the case (see ``match_frames``).
    """
    amap, map_note = _load_map(case)
    poses, records = match_frames(case, result)
    idx, traj = trajectory_errors(case, result)
    times = np.asarray(case.timestamps)
    gt_pos = np.stack([p.position for p in case.poses_gt])
    est_pos = np.stack([p.position for p in result.poses]) if result.poses else None
    gt_branch = [lab.branch for lab in case.labels]
    pred_branch = [r.branch if r is not None else None for r in records]
    order = _ordered_branches(amap, gt_branch, pred_branch)
    colors = _branch_colors(order)

    sections = [_section("Metrics", _metrics_table(metrics))]
    sections.append(_section("Trajectory over the airway", _notes([map_note]) + _img(
        _trajectory_plot(amap, gt_pos, est_pos), "trajectories")))
    if idx:
        sections.append(_section("Error over time", _img(_error_plot(
            times[idx], traj.trans_errors_mm, traj.rot_errors_deg,
            [gt_branch[i] for i in idx], colors), "errors") + '<p class="caption">Frames '
            "without ground truth are not shown; red bands: frames without an estimate.</p>"))
    else:
        sections.append(_section("Error over time", _notes(["no frame has ground truth"])))
    if order:
        sections.append(_section("Branch timeline", _img(
            _branch_timeline(times, gt_branch, pred_branch, order), "branches")))
    sample = _sample_indices(len(case.labels))
    frames, video_note = _read_frames(case.video_path, sample)
    views, view_note = _virtual_views(amap, case.intrinsics, [poses[i] for i in sample])
    if sample:
        sections.append(_section("Sample frames", _notes([video_note, view_note]) + _img(
            _frames_plot(case, sample, frames, records, views), "frames")
            + '<p class="caption">Titles: ground-truth branch / predicted branch. Green '
            "circles: ground-truth landmarks; orange crosses: predicted landmarks.</p>"))
    page = _page(f"BREATH-VL report: {case.path.name}",
                 f"case {case.path} · result {result.path} · {len(case.labels)} frames",
                 sections)
    return _write(out_path, page)


def write_case_report(case: Case, out_path: str | Path) -> Path:
    """Write the HTML page of a case without a result (ground truth only).

    Sections: ground-truth trajectory over the airway, branch timeline, degradation
    timeline (``labels[].degradations`` and frames without ground truth), sample
    frames with the ground-truth landmarks drawn on them.
    """
    amap, map_note = _load_map(case)
    times = np.asarray(case.timestamps)
    gt_pos = np.stack([p.position for p in case.poses_gt])
    gt_branch = [lab.branch for lab in case.labels]
    order = _ordered_branches(amap, gt_branch)
    n_gt = sum(1 for lab in case.labels if lab.has_gt)
    summary = (f"<table><tr><td>frames</td><td class=\"num\">{len(case.labels)}</td></tr>"
               f"<tr><td>frames with ground truth</td><td class=\"num\">{n_gt}</td></tr>"
               f"<tr><td>frame rate</td><td class=\"num\">{case.fps:g} fps</td></tr>"
               f"<tr><td>image size</td><td class=\"num\">{case.intrinsics.width} × "
               f"{case.intrinsics.height} px</td></tr>"
               f"<tr><td>branches visited</td><td class=\"num\">{len(order)}</td></tr></table>")
    sections = [_section("Case", summary)]
    sections.append(_section("Ground-truth trajectory over the airway", _notes([map_note])
                             + _img(_trajectory_plot(amap, gt_pos, None), "trajectory")))
    if order:
        sections.append(_section("Branch timeline", _img(
            _branch_timeline(times, gt_branch, None, order), "branches")))
    if len(times):
        sections.append(_section("Degradations", _img(_degradation_timeline(times, case),
                                                      "degradations")))
    sample = _sample_indices(len(case.labels))
    frames, video_note = _read_frames(case.video_path, sample)
    if sample:
        sections.append(_section("Sample frames", _notes([video_note]) + _img(
            _frames_plot(case, sample, frames, None, None), "frames")
            + '<p class="caption">Green circles: ground-truth landmarks.</p>'))
    page = _page(f"BREATH-VL case: {case.path.name}",
                 f"case {case.path} · ground truth only (no result yet)", sections)
    return _write(out_path, page)


def write_folder_report(case_dir: str | Path, result_dir: str | Path | None,
                        out_path: str | Path, metrics: dict[str, Any] | None = None) -> Path:
    """The report of the case folder ``case_dir``: of the result folder
    ``result_dir`` against it (``metrics`` evaluated when None), or of the ground
    truth alone when ``result_dir`` is None. Returns the page's path."""
    from breathvl.io.case import read_case, read_result
    from breathvl.metrics.evaluate import evaluate

    case = read_case(case_dir)
    if result_dir is None:
        return write_case_report(case, out_path)
    result = read_result(result_dir)
    return write_report(case, result, evaluate(case, result) if metrics is None else metrics,
                        out_path)
