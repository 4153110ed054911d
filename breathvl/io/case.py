"""Case folders (a recorded or generated procedure with ground truth) and result
folders (what a tracker estimated for a case).

Case folder::

    airway.ply          surface mesh, mm, CT frame (lumen inside)
    centerline.json     the centerline tree (schema in breathvl.airway.io)
    camera.json         {"K": 3x3, "distortion": [k1 k2 p1 p2 k3], "width", "height", "fps"}
    video.mp4           the frames, in order
    poses_gt.tum        ground-truth camera-to-world poses, one per frame
    labels.jsonl        one line per frame, see FrameLabel
    case.json           seed, generator version, counts (free-form, documented by the writer)

Result folder::

    poses.tum           estimated poses; frames matched to the case by timestamp
    frames.jsonl        one line per frame, see FrameEstimate
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationError

from breathvl.errors import InvalidCase
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.optics import FieldOfView, ScopeOptics, read_optics, write_optics
from breathvl.io.text import read_utf8
from breathvl.io.tum import read_tum

CASE_FILES = ("airway.ply", "centerline.json", "camera.json", "video.mp4", "poses_gt.tum",
              "labels.jsonl", "case.json")


class LandmarkModel(BaseModel):
    """A landmark in a frame: branch name and pixel coordinates (corner origin)."""

    model_config = ConfigDict(extra="allow")
    name: str
    x: float
    y: float


class FrameLabel(BaseModel):
    """Ground truth of one frame (a line of ``labels.jsonl``).

    ``has_gt`` is false for frames too degraded to label; every metric skips them.
    ``branch`` and ``insertion_depth`` are then null.
    """

    model_config = ConfigDict(extra="allow")
    t: float
    frame: int = Field(ge=0)
    has_gt: bool
    branch: str | None
    insertion_depth: float | None = Field(default=None, ge=0.0, le=1.0)
    landmarks: list[LandmarkModel] = Field(default_factory=list)
    degradations: list[str] = Field(default_factory=list)


TrackingStateName = Literal["tracking", "uncertain", "lost"]
TRACKING_STATES: tuple[str, ...] = get_args(TrackingStateName)
"""The values of ``FrameEstimate.tracking_state``, in this order everywhere
(:class:`breathvl.tracking.quality.TrackingState`)."""


class FrameEstimate(BaseModel):
    """What a tracker estimated for one frame (a line of ``frames.jsonl``).

    Only ``t`` and ``frame`` are required (results of other trackers need not have
    the rest). ``semantic_valid`` is δ_t (the frame started from a semantic pose),
    ``status`` is ``ok``, ``held:<why>`` or ``semantic-only``, ``cost`` the FAM cost
    at the estimate, ``timing_ms`` wall time per stage, ``proposal`` the semantic
    proposal that arrived for this frame (SemanticProposal.to_dict()).
    ``tracking_state`` (``tracking``, ``uncertain``, ``lost``), ``confidence`` (in
    [0, 1]) and ``position_spread_mm`` (mm, >= 0) say how far the pose can be
    trusted (:mod:`breathvl.tracking.quality`); null for methods that do not
    estimate it.
    """

    model_config = ConfigDict(extra="allow")
    t: float
    frame: int = Field(ge=0)
    branch: str | None = None
    insertion_depth: float | None = None
    landmarks: list[LandmarkModel] = Field(default_factory=list)
    semantic_valid: bool | None = None
    status: str | None = None
    cost: float | None = None
    timing_ms: dict[str, float] = Field(default_factory=dict)
    proposal: dict[str, Any] | None = None
    tracking_state: TrackingStateName | None = None
    confidence: float | None = Field(default=None, ge=0.0, le=1.0)
    position_spread_mm: float | None = Field(default=None, ge=0.0)


def count_tracking_states(records: Sequence[FrameEstimate]) -> dict[str, int] | None:
    """Frames per tracking state (every state, in :data:`TRACKING_STATES` order, 0
    included), or None when no record has one (a method that does not estimate it)."""
    if all(r.tracking_state is None for r in records):
        return None
    return {s: sum(r.tracking_state == s for r in records) for s in TRACKING_STATES}


class CameraModel(BaseModel):
    model_config = ConfigDict(extra="allow")
    K: Annotated[list[Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]],
                 Field(min_length=3, max_length=3, description="3x3 camera matrix, px")]
    distortion: list[float] = Field(default_factory=lambda: [0.0] * 5)
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fps: float = Field(gt=0)


def write_jsonl(path: str | Path, records: Sequence[BaseModel]) -> None:
    with open(path, "w") as f:
        for r in records:
            f.write(r.model_dump_json() + "\n")


def read_jsonl(path: str | Path, model: type[BaseModel]) -> list[Any]:
    """Parse every non-empty line of ``path`` as ``model``; errors name the line."""
    p = Path(path)
    if not p.is_file():
        raise InvalidCase(f"{p} does not exist")
    out = []
    for lineno, line in enumerate(read_utf8(p, InvalidCase).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            out.append(model.model_validate_json(line))
        except ValidationError as e:
            first = e.errors()[0]
            loc = ".".join(str(v) for v in first["loc"])
            raise InvalidCase(f"{p}:{lineno}: {loc}: {first['msg']}") from None
    return out


def write_camera(path: str | Path, intrinsics: Intrinsics, fps: float) -> None:
    d = intrinsics.to_dict()
    d["fps"] = float(fps)
    Path(path).write_text(json.dumps(d, indent=2) + "\n")


CAMERA_FIELDS = ("K", "width", "height", "fps")
"""What a camera.json needs for tracking (``distortion`` defaults to none)."""
HOW_TO_GET_K = ("measure K with `breathvl camera calibrate --checkerboard IMAGES_OR_VIDEO "
                "--out camera.json`, or merge the optics into the case's camera.json with "
                "`breathvl camera calibrate --video V --into camera.json` (docs/real-scopes.md)")


def validation_problems(e: ValidationError) -> str:
    """A pydantic ValidationError as one line: the missing fields together, then each
    other problem as ``field: message``."""
    missing = [".".join(str(v) for v in err["loc"]) for err in e.errors()
               if err["type"] == "missing"]
    others = [f"{'.'.join(str(v) for v in err['loc']) or '(file)'}: {err['msg']}"
              for err in e.errors() if err["type"] != "missing"]
    parts = ([f"missing {', '.join(missing)}"] if missing else []) + others
    return "; ".join(parts)


def update_camera(path: str | Path, intrinsics: Intrinsics, fps: float,
                  base: str | Path | None = None) -> None:
    """Write ``path`` as ``base``'s camera description (default ``path`` itself when it
    exists; its optics block and other fields are kept) with K, distortion, width,
    height and fps replaced."""
    p = Path(path)
    src = Path(base) if base is not None else p
    d: dict[str, Any] = {}
    if src.is_file():
        try:
            d = json.loads(read_utf8(src, InvalidCase))
        except ValueError as e:
            raise InvalidCase(f"{src}: not JSON: {e}") from None
        if not isinstance(d, dict):
            raise InvalidCase(f"{src}: a camera description is a JSON object")
    d.update(intrinsics.to_dict())
    d["fps"] = float(fps)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(d, indent=2) + "\n")


def _camera_model(p: Path) -> CameraModel:
    if not p.is_file():
        raise InvalidCase(f"{p} does not exist")
    try:
        doc = json.loads(read_utf8(p, InvalidCase))
    except ValueError as e:
        raise InvalidCase(f"{p}: not JSON: {e}") from None
    if not isinstance(doc, dict):
        raise InvalidCase(f"{p}: a camera description is a JSON object")
    if not any(k in doc for k in CAMERA_FIELDS):
        what = "only a scope's optics block" if "optics" in doc else "no camera"
        raise InvalidCase(f"{p} holds {what} (no K, width, height, fps), and tracking needs "
                          f"the camera matrix: {HOW_TO_GET_K}")
    try:
        return CameraModel.model_validate(doc)
    except ValidationError as e:
        raise InvalidCase(f"{p}: invalid camera description: {validation_problems(e)}"
                          ) from None


def _intrinsics(p: Path, cam: CameraModel) -> Intrinsics:
    try:
        return Intrinsics.from_dict(cam.model_dump())
    except ValidationError as e:
        raise InvalidCase(f"{p}: invalid camera description: {validation_problems(e)}"
                          ) from None
    except ValueError as e:
        raise InvalidCase(f"{p}: invalid camera description: {' '.join(str(e).split())}"
                          ) from None


def read_camera(path: str | Path) -> tuple[Intrinsics, float]:
    """camera.json -> (intrinsics, fps), for readers that do not apply a real scope's
    optics: a camera.json with an ``optics`` block is refused (InvalidCase), since
    they would ignore it. Whatever applies them (``breathvl track``, the stack's
    client, QA jobs, recordings) reads it with :func:`read_scope`."""
    p = Path(path)
    cam = _camera_model(p)
    if cam.model_extra and cam.model_extra.get("optics"):
        raise InvalidCase(
            f"{p} carries scope optics (crop, field of view, vignetting: "
            f"docs/formats.md), which this reader would ignore, so it refuses: read it "
            f"with breathvl.io.case.read_scope, which returns them to apply")
    return _intrinsics(p, cam), cam.fps


def read_scope(path: str | Path) -> tuple[Intrinsics, float, ScopeOptics | None]:
    """camera.json -> (intrinsics, fps, optics or None): the camera describes the
    scope's view (the cropped frame when the optics have a crop)."""
    p = Path(path)
    cam = _camera_model(p)
    optics = read_optics(p) if cam.model_extra and cam.model_extra.get("optics") else None
    k = _intrinsics(p, cam)
    if optics is not None and optics.crop is not None and optics.crop[2:] != (k.width,
                                                                               k.height):
        raise InvalidCase(f"{p}: the crop is {optics.crop[2]}x{optics.crop[3]} px but the "
                          f"camera {k.width}x{k.height}: the camera describes the cropped "
                          f"frame")
    return k, cam.fps, optics


FOV_MASK_FILE = "fov.png"
"""The name :func:`write_scope` gives a mask field of view beside camera.json."""


def write_scope(path: str | Path, intrinsics: Intrinsics, fps: float,
                optics: ScopeOptics | None) -> None:
    """camera.json with a real scope's ``optics`` block (docs/formats.md; none when
    ``optics`` is None). A mask field of view (a file elsewhere, or one held in
    memory) is written beside it as :data:`FOV_MASK_FILE` (8-bit grey, 255 inside),
    which the block names; InvalidCase when the mask is not of the camera's size."""
    p = Path(path)
    write_camera(p, intrinsics, fps)
    if optics is None:
        return
    if optics.fov is not None and optics.fov.kind == "mask":
        inside = optics.fov_mask(intrinsics.width, intrinsics.height)
        if not cv2.imwrite(str(p.parent / FOV_MASK_FILE), np.where(inside, 255, 0)
                           .astype(np.uint8)):
            raise InvalidCase(f"{p.parent / FOV_MASK_FILE}: cannot write the mask")
        optics = replace(optics, fov=FieldOfView("mask", mask_file=Path(FOV_MASK_FILE)))
    write_optics(p, optics)


@dataclass
class Case:
    """A case folder read into memory (the map and video are loaded on demand: the
    map by :func:`breathvl.airway.io.load_case_map`)."""

    path: Path
    intrinsics: Intrinsics
    fps: float
    timestamps: NDArray[np.float64]
    poses_gt: list[Pose]
    labels: list[FrameLabel]
    info: dict[str, Any]

    @property
    def video_path(self) -> Path:
        return self.path / "video.mp4"


def read_case(path: str | Path) -> Case:
    """Read a case folder; raises InvalidCase naming what is missing or inconsistent."""
    p = Path(path)
    if not p.is_dir():
        raise InvalidCase(f"case folder {p} does not exist")
    missing = [f for f in ("camera.json", "poses_gt.tum", "labels.jsonl") if not (p / f).exists()]
    if missing:
        raise InvalidCase(f"case folder {p} lacks {', '.join(missing)}")
    intrinsics, fps, _ = read_scope(p / "camera.json")  # labels are of the cropped frame
    ts, poses = read_tum(p / "poses_gt.tum")
    labels = read_jsonl(p / "labels.jsonl", FrameLabel)
    if len(labels) != len(poses):
        raise InvalidCase(f"{p}: {len(labels)} labels but {len(poses)} ground-truth poses")
    info = json.loads((p / "case.json").read_text()) if (p / "case.json").exists() else {}
    return Case(p, intrinsics, fps, ts, poses, labels, info)


@dataclass
class Result:
    """A result folder read into memory."""

    path: Path
    timestamps: NDArray[np.float64]
    poses: list[Pose]
    frames: list[FrameEstimate]


def read_result(path: str | Path) -> Result:
    p = Path(path)
    if not p.is_dir():
        raise InvalidCase(f"result folder {p} does not exist")
    ts, poses = read_tum(p / "poses.tum")
    frames = read_jsonl(p / "frames.jsonl", FrameEstimate) if (p / "frames.jsonl").exists() else []
    return Result(p, ts, poses, frames)


def write_result(path: str | Path, timestamps: Sequence[float], poses: Sequence[Pose],
                 frames: Sequence[FrameEstimate]) -> None:
    from breathvl.io.tum import write_tum

    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    write_tum(p / "poses.tum", timestamps, poses)
    write_jsonl(p / "frames.jsonl", frames)
