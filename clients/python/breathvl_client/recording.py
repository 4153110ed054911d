"""A fetched recording folder (``recordings fetch``), as ``replay`` and ``jobs submit
--recording`` read it: ``recording.json`` (what was recorded, with which settings),
``frames.bin`` (the frames as sent: records of a 4-byte little-endian length and a
serialized ``Frame``), ``poses.tum`` and ``frames.jsonl`` (the recorded poses), and
the case files ``camera.json`` and ``video.mp4``. The gateway writes the folder
(docs/recordings.md)."""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from breathvl_client.errors import UsageError
from breathvl_wire.poses import quaternion_to_matrix
from breathvl_wire.v1 import tracking_pb2

FRAMES_BIN = "frames.bin"
RECORDING_JSON = "recording.json"
POSES_TUM = "poses.tum"
FRAMES_JSONL = "frames.jsonl"
PROPOSALS_JSONL = "proposals.jsonl"
CAMERA_JSON = "camera.json"
VIDEO_MP4 = "video.mp4"
RECORD_HEADER = struct.Struct("<I")
MAX_RECORD_BYTES = 64 * 1024 * 1024
"""A longer record is a corrupt length (a frame on the wire is far smaller)."""


@dataclass(frozen=True)
class RecordingInfo:
    """What ``recording.json`` says that the client uses (``open``: the session's
    ``OpenSession`` in protobuf's JSON mapping; ``frames``: the records of
    ``frames.bin``)."""

    recording_id: str
    patient_id: str
    map_version: int
    method: str
    schedule: str
    fps: float
    frames: int = 0
    open: dict[str, Any] = field(default_factory=dict)


def read_recording(folder: Path) -> RecordingInfo:
    """The folder's ``recording.json``; UsageError naming what is wrong."""
    if not folder.is_dir():
        raise UsageError(f"{folder}: no such recording folder")
    p = folder / RECORDING_JSON
    if not p.is_file():
        raise UsageError(f"{folder} is not a recording: it has no {RECORDING_JSON}")
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise UsageError(f"{p}: not JSON: {e}") from None
    if not isinstance(d, dict):
        raise UsageError(f"{p}: not a recording's description (a JSON object)")
    kinds: dict[str, tuple[type, ...]] = {
        "recording_id": (str,), "patient_id": (str,), "map_version": (int,),
        "method": (str,), "schedule": (str,), "fps": (int, float)}
    for key, types in kinds.items():
        if not isinstance(d.get(key), types) or isinstance(d.get(key), bool):
            raise UsageError(f"{p}: {key} is missing or not a {types[0].__name__}")
    opened = d.get("open") or {}
    if not isinstance(opened, dict):
        raise UsageError(f"{p}: open is not an object")
    return RecordingInfo(recording_id=d["recording_id"], patient_id=d["patient_id"],
                         map_version=d["map_version"], method=d["method"],
                         schedule=d["schedule"], fps=float(d["fps"]),
                         frames=int(d.get("frames") or 0), open=opened)


def read_frames_bin(path: Path) -> Iterator[tracking_pb2.Frame]:
    """The recorded frames in order. A truncated last record (the gateway died
    mid-frame) ends them; a corrupt length or a record that is not a Frame is a
    UsageError naming the file."""
    if not path.is_file():
        raise UsageError(f"{path} does not exist")
    with path.open("rb") as f:
        i = offset = 0
        while True:
            head = f.read(RECORD_HEADER.size)
            if len(head) < RECORD_HEADER.size:
                return
            (n,) = RECORD_HEADER.unpack(head)
            if n > MAX_RECORD_BYTES:
                raise UsageError(f"{path}: corrupt record length {n} at byte {offset} "
                                 f"(at most {MAX_RECORD_BYTES})")
            body = f.read(n)
            if len(body) < n:
                return
            try:
                yield tracking_pb2.Frame.FromString(body)
            except DecodeError as e:
                raise UsageError(f"{path}: record {i} is not a Frame ({e})") from None
            i += 1
            offset += RECORD_HEADER.size + n


def _complete_lines(path: Path) -> list[str]:
    """The lines of ``path`` that end with a newline (a last line cut short by a
    writer that died is left out)."""
    if not path.is_file():
        return []
    return path.read_text(encoding="utf-8").split("\n")[:-1]


@dataclass(frozen=True)
class RecordedPose:
    """A pose of the recording's ``poses.tum``: t (s), rotation (3, 3) and position
    (3,) mm, camera-to-CT."""

    t: float
    rotation: np.ndarray
    position: np.ndarray


def read_recorded_poses(folder: Path) -> dict[int, RecordedPose]:
    """Frame index -> the pose of the recording's ``poses.tum``, paired line by line
    with ``frames.jsonl`` (both appended per frame; a truncated last line is left
    out); UsageError for a line that is not a pose."""
    poses = [s for s in _complete_lines(folder / POSES_TUM)
             if s.strip() and not s.startswith("#")]
    records = [s for s in _complete_lines(folder / FRAMES_JSONL) if s.strip()]
    out: dict[int, RecordedPose] = {}
    for lineno, (line, rec) in enumerate(zip(poses, records, strict=False), start=1):
        try:
            v = [float(x) for x in line.split()]
            frame = int(json.loads(rec)["frame"])
            if len(v) != 8:
                raise ValueError(f"{len(v)} values")
            q = np.array([v[7], v[4], v[5], v[6]])
            out[frame] = RecordedPose(v[0], quaternion_to_matrix(q / np.linalg.norm(q)),
                                      np.asarray(v[1:4], dtype=np.float64))
        except (ValueError, KeyError, TypeError) as e:
            raise UsageError(f"{folder / POSES_TUM}: pose {lineno}: {e}") from None
    return out
