"""Perception alone on a recorded video, for QA: ``breathvl perceive``.

:func:`perceive_video` runs the lumen detector (with the scope's optics from
camera.json: crop, field of view, vignetting) and the shading depth over a video
and writes, into an output folder:

- ``lumens.jsonl``: one line per processed frame, ``{"frame": i, "lumens": [{"x",
  "y", "area", "level", "track_id", "parent_id"}]}``; x, y px of the scope's view
  (the cropped frame), origin at the top-left corner; area px²; ``parent_id`` is the
  ``track_id`` of the enclosing lumen, null for a top-level one. Lumens are tracked
  over the processed frames (ids stay while a lumen is seen).
- ``contact_sheet.png``: up to ``sheet_frames`` of the processed frames, two to a
  row, each as three panels side by side: the frame with its lumens (leaves filled, parents as
  rings) and the field of view's outline; the shading depth (log, dark = near); the
  field of view over the flat-fielded red channel the detector reads.
- ``perceive.json``: what was run: the video, frames, the optics used, the camera
  the depth assumed.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase
from breathvl.geometry import Intrinsics
from breathvl.io.optics import ScopeOptics, flat_field
from breathvl.io.video import count_frames, read_frames
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.lumens import Lumen, LumenDetector

#: Longest side, px, of one panel of the contact sheet.
PANEL_PX = 240
#: Frames side by side on one row of the contact sheet (each as three panels).
SHEET_COLUMNS = 2


@dataclass(frozen=True)
class PerceiveResult:
    """Where :func:`perceive_video` wrote, and how many frames it processed."""

    lumens_jsonl: Path
    contact_sheet: Path
    summary: Path
    frames: int


def lumen_record(frame_index: int, lumens: Sequence[Lumen]) -> dict[str, Any]:
    """One line of lumens.jsonl."""
    return {"frame": int(frame_index),
            "lumens": [{"x": round(lu.x, 2), "y": round(lu.y, 2), "area": round(lu.area, 1),
                        "level": lu.level, "track_id": lu.track_id,
                        "parent_id": lu.parent_id} for lu in lumens]}


def leaf_lumens(lumens: Sequence[Lumen]) -> list[Lumen]:
    """The lumens with no child lumen (what a person points at as an opening)."""
    parents = {lu.parent_id for lu in lumens if lu.parent_id is not None}
    return [lu for lu in lumens if lu.track_id not in parents]


def _log_depth_image(depth: NDArray[np.float32]) -> NDArray[np.uint8]:
    lg = np.log(np.maximum(depth, 1e-6))
    lo, hi = np.percentile(lg, [2, 98])
    u8 = (np.clip((lg - lo) / max(float(hi - lo), 1e-6), 0, 1) * 255).astype(np.uint8)
    return np.asarray(cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS),
                                   cv2.COLOR_BGR2RGB), np.uint8)


def _panels(index: int, frame: NDArray[np.uint8], lumens: Sequence[Lumen],
            depth: NDArray[np.float32], inside: NDArray[np.bool_],
            gain: NDArray[np.float32] | None) -> NDArray[np.uint8]:
    h, w = frame.shape[:2]
    f = PANEL_PX / max(h, w)
    size = (max(1, round(w * f)), max(1, round(h * f)))

    def fit(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        return np.asarray(cv2.resize(img, size, interpolation=cv2.INTER_AREA), np.uint8)

    outline, _ = cv2.findContours(cv2.resize(inside.astype(np.uint8), size,
                                             interpolation=cv2.INTER_NEAREST),
                                  cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    a = fit(frame).copy()
    cv2.drawContours(a, outline, -1, (0, 255, 255), 1)
    leaves = {lu.track_id for lu in leaf_lumens(lumens)}
    for lu in lumens:
        c = (round(lu.x * f), round(lu.y * f))
        if lu.track_id in leaves:
            cv2.circle(a, c, 5, (80, 255, 80), -1)
            cv2.circle(a, c, 5, (0, 0, 0), 1)
        else:
            cv2.circle(a, c, 8, (255, 200, 0), 1)
    title = f"frame {index}: {len(leaves)} opening{'' if len(leaves) == 1 else 's'}"
    cv2.putText(a, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    b = fit(_log_depth_image(depth))
    red = frame[..., 0] if gain is None else flat_field(frame[..., 0], gain)
    c_img = fit(np.repeat(np.where(inside, red, 0)[..., None], 3, axis=2).astype(np.uint8))
    c_img = np.ascontiguousarray(c_img)
    cv2.drawContours(c_img, outline, -1, (0, 255, 255), 1)
    return np.hstack([a, b, c_img])


def perceive_video(video: str | Path, out: str | Path, optics: ScopeOptics | None = None,
                   intrinsics: Intrinsics | None = None,
                   frames: Sequence[int] | None = None, sheet_frames: int = 12,
                   progress: Callable[[int, int], None] | None = None) -> PerceiveResult:
    """Lumens (and the shading depth, for the sheet) of a video's frames.

    Args:
        video: the recording.
        out: output folder (created).
        optics: the scope's crop, field of view and vignetting (none: the whole frame,
            no flat field).
        intrinsics: the camera of the cropped frame, for the shading depth; without
            one the depth assumes :meth:`Intrinsics.default_bronchoscope` resized to
            the frame (and perceive.json says so).
        frames: frame indices to process (increasing order is not required; each
            must exist); None = every frame.
        sheet_frames: at most this many processed frames go on the contact sheet,
            evenly spaced.
        progress: called with (processed, total) after each frame.

    Raises InvalidCase for a video that cannot be read, a frame index beyond its
    end, a negative index, or a camera of another size than the cropped frame;
    BadFrame for a crop that does not fit.
    """
    optics = optics or ScopeOptics()
    out = Path(out)
    total_declared = count_frames(video)
    wanted: set[int] | None = None
    if frames is not None:
        if any(i < 0 for i in frames):
            raise InvalidCase(f"frame indices must be >= 0, got {sorted(frames)[0]}")
        wanted = {int(i) for i in frames}
        if not wanted:
            raise InvalidCase("no frames to process")
    total = len(wanted) if wanted is not None else total_declared
    # the sheet's frames, by position among the processed ones, chosen up front so that
    # only those are kept in memory (the declared count may be off by a few)
    pick = set(np.unique(np.linspace(0, max(total - 1, 0), max(1, min(sheet_frames, total)))
                         .round().astype(int)).tolist())
    detector: LumenDetector | None = None
    depth_est: ShadingDepthEstimator | None = None
    camera_note = "camera.json"
    records: list[dict[str, Any]] = []
    kept: list[tuple[int, NDArray[np.uint8], list[Lumen]]] = []
    inside: NDArray[np.bool_] | None = None
    gain: NDArray[np.float32] | None = None
    last = -1
    for i, raw in enumerate(read_frames(video)):
        last = i
        if wanted is not None and i not in wanted:
            continue
        frame = optics.cropped(raw)
        h, w = frame.shape[:2]
        if detector is None:
            detector = LumenDetector.for_scope(optics, (w, h))
            inside = optics.fov_mask(w, h)
            gain = optics.vignetting.gain_map(w, h) if optics.vignetting is not None else None
            k = intrinsics
            if k is None:
                k = Intrinsics.default_bronchoscope().resized(w, h)
                camera_note = ("default (no camera matrix given): "
                               "Intrinsics.default_bronchoscope resized to the frame")
            elif (k.width, k.height) != (w, h):
                raise InvalidCase(f"the camera is {k.width}x{k.height} px but the scope's "
                                  f"view is {w}x{h} px")
            depth_est = ShadingDepthEstimator(k, vignetting=optics.vignetting)
        lumens = detector.detect(frame)
        records.append(lumen_record(i, lumens))
        if len(records) - 1 in pick or not kept:
            kept.append((i, frame, lumens))
        if progress is not None:
            progress(len(records), total)
        if wanted is not None and len(records) == len(wanted):
            break
    if wanted is not None:
        missing = sorted(wanted - {r["frame"] for r in records})
        if missing:
            raise InvalidCase(f"frame {missing[0]} is beyond the video's end (its last "
                              f"frame is {last})")
    if not records or detector is None or depth_est is None or inside is None:
        raise InvalidCase(f"{video}: no frames decoded")
    out.mkdir(parents=True, exist_ok=True)
    lumens_path = out / "lumens.jsonl"
    with open(lumens_path, "w") as fh:
        for r in records:
            fh.write(json.dumps(r) + "\n")
    tiles = [_panels(i, frame, lumens, depth_est.estimate(frame), inside, gain)
             for i, frame, lumens in kept]
    if len(tiles) % SHEET_COLUMNS:
        tiles += [np.zeros_like(tiles[0])] * (SHEET_COLUMNS - len(tiles) % SHEET_COLUMNS)
    rows = [np.hstack(tiles[r:r + SHEET_COLUMNS]) for r in range(0, len(tiles), SHEET_COLUMNS)]
    header = np.zeros((18, rows[0].shape[1], 3), np.uint8)
    pw = tiles[0].shape[1] // 3
    for col in range(SHEET_COLUMNS):
        for k_, t in enumerate(("frame, lumens (green: openings), field of view",
                                "shading depth (log, dark = near)",
                                "red channel the detector reads")):
            cv2.putText(header, t, (col * tiles[0].shape[1] + k_ * pw + 4, 13),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1)
    sheet = out / "contact_sheet.png"
    cv2.imwrite(str(sheet), cv2.cvtColor(np.vstack([header, *rows]), cv2.COLOR_RGB2BGR))
    summary = out / "perceive.json"
    summary.write_text(json.dumps({
        "video": str(video), "frames_processed": len(records),
        "optics": optics.to_dict(), "depth_camera": camera_note,
        "sheet_frames": [k[0] for k in kept]}, indent=2) + "\n")
    return PerceiveResult(lumens_jsonl=lumens_path, contact_sheet=sheet, summary=summary,
                          frames=len(records))
