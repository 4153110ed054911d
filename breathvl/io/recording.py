"""Recordings of ``Track`` sessions: a case folder plus the result files.

A recording folder (``BREATHVL_DATA_DIR/recordings/<recording_id>/`` on the gateway,
and the folder ``breathvl-client recordings fetch`` writes)::

    airway.ply, centerline.json   the session's map version (written at the start)
    camera.json                   the session's camera and fps, and a real scope's
                                  optics less the crop (fov.png beside it for a
                                  mask field of view)
    frames.bin                    the frames as the client sent them (no re-encoding):
                                  records of a 4-byte little-endian length and a
                                  serialized ``Frame`` message of the wire contract
                                  (protos/breathvl/v1/tracking.proto), appended per
                                  frame; this module reads the records as bytes
                                  (the services and the client parse them)
    poses.tum, frames.jsonl       the session's poses and FrameEstimate records, as
                                  the client writes them (appended per frame)
    proposals.jsonl               one line per semantic proposal: {"frame", ...}
    track.json                    counts, written when the recording closes
    recording.json                RecordingInfo (ids, settings, state, counts),
                                  written at the start and at the close
    video.mp4                     the frames decoded (cropped to the optics' crop, as
                                  tracked), built when the recording closes (or on
                                  demand, :func:`write_recording_video`)

Every per-frame file is append-only, a frame's lines written together, so a
recording whose gateway died is readable up to its last complete frame:
:func:`iter_frame_records` stops at the last complete record of ``frames.bin``.
"""

from __future__ import annotations

import json
import os
import re
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, Field, ValidationError

from breathvl.errors import InvalidCase
from breathvl.geometry import Pose
from breathvl.io.case import read_scope
from breathvl.io.video import write_video

FRAMES_BIN = "frames.bin"
RECORDING_JSON = "recording.json"
POSES_TUM = "poses.tum"
FRAMES_JSONL = "frames.jsonl"
PROPOSALS_JSONL = "proposals.jsonl"
TRACK_JSON = "track.json"
CAMERA_JSON = "camera.json"
VIDEO_MP4 = "video.mp4"
APPENDED_FILES = (FRAMES_BIN, POSES_TUM, FRAMES_JSONL, PROPOSALS_JSONL)
"""The files a recording appends to per frame (in the order a frame writes them)."""
RECORD_HEADER = struct.Struct("<I")
MAX_RECORD_BYTES = 64 * 1024 * 1024
"""A longer record is a corrupt length (a frame on the wire is far smaller)."""
RECORDING_FORMAT = 1
RecordingState = Literal["recording", "complete", "stopped", "interrupted"]
_RECORDING_ID = re.compile(r"[0-9a-f]{32}")


class InvalidRecording(InvalidCase):
    """A recording folder or file that cannot be read (names the file)."""


def is_recording_id(value: str) -> bool:
    """32 lowercase hexadecimal digits (what the gateway gives out; never a path)."""
    return bool(_RECORDING_ID.fullmatch(value))


# -- frames.bin ----------------------------------------------------------------------
def frame_record(data: bytes) -> bytes:
    """One ``frames.bin`` record: the length of ``data`` then ``data``."""
    if len(data) > MAX_RECORD_BYTES:
        raise ValueError(f"a frame of {len(data)} bytes is over {MAX_RECORD_BYTES}")
    return RECORD_HEADER.pack(len(data)) + data


def iter_frame_records(path: str | Path) -> Iterator[bytes]:
    """The records of ``frames.bin`` in order. A truncated last record (a header or
    a body cut short: the writer died mid-frame) ends the iteration; a length over
    :data:`MAX_RECORD_BYTES` raises InvalidRecording naming the file and offset."""
    p = Path(path)
    if not p.is_file():
        raise InvalidRecording(f"{p} does not exist")
    with p.open("rb") as f:
        offset = 0
        while True:
            head = f.read(RECORD_HEADER.size)
            if len(head) < RECORD_HEADER.size:
                return
            (n,) = RECORD_HEADER.unpack(head)
            if n > MAX_RECORD_BYTES:
                raise InvalidRecording(f"{p}: corrupt record length {n} at byte {offset} "
                                       f"(at most {MAX_RECORD_BYTES})")
            body = f.read(n)
            if len(body) < n:
                return
            offset += RECORD_HEADER.size + n
            yield body


def complete_frames_length(path: str | Path) -> int:
    """The byte length of ``frames.bin``'s complete records (a writer resuming the
    file cuts it there)."""
    return sum(RECORD_HEADER.size + len(r) for r in iter_frame_records(path))


# -- recording.json ------------------------------------------------------------------
class RecordingInfo(BaseModel):
    """``recording.json``: what was recorded, with which settings, and how it ended.

    ``open`` is the session's ``OpenSession`` as JSON (protobuf's JSON mapping,
    field names as in the proto); ``created`` and ``closed`` are Unix times (s);
    ``state`` is ``recording`` (still being written), ``complete`` (the session
    closed normally), ``stopped`` (the quota was reached or the disk was full;
    ``stop_reason`` says which, tracking went on) or ``interrupted`` (the stream
    ended abnormally: the session may still be resumed and the recording
    continued); ``frames`` and ``bytes`` count ``frames.bin``'s records and the
    bytes the recording wrote.
    """

    format: int = RECORDING_FORMAT
    recording_id: str
    session_id: str
    patient_id: str
    map_version: int
    method: str
    schedule: str
    fps: float
    open: dict[str, Any] = Field(default_factory=dict)
    created: float
    closed: float | None = None
    state: RecordingState = "recording"
    stop_reason: str | None = None
    frames: int = 0
    bytes: int = 0


def write_recording_info(folder: str | Path, info: RecordingInfo) -> None:
    """Write ``recording.json`` whole or not at all (a temporary file renamed)."""
    p = Path(folder) / RECORDING_JSON
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(info.model_dump_json(indent=2) + "\n")
    os.replace(tmp, p)


def read_recording_info(folder: str | Path) -> RecordingInfo:
    p = Path(folder) / RECORDING_JSON
    if not p.is_file():
        raise InvalidRecording(f"{Path(folder)} is not a recording: it has no {RECORDING_JSON}")
    try:
        return RecordingInfo.model_validate_json(p.read_bytes())
    except ValidationError as e:
        raise InvalidRecording(f"{p}: {e.errors()[0]['msg']}") from None


def write_track_summary(folder: str | Path, summary: dict[str, Any]) -> None:
    (Path(folder) / TRACK_JSON).write_text(json.dumps(summary, indent=2, allow_nan=False)
                                           + "\n")


def folder_bytes(folder: str | Path) -> int:
    """The bytes of the files under ``folder`` (0 when it does not exist)."""
    total = 0
    for root, _dirs, files in os.walk(folder):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except FileNotFoundError:  # deleted meanwhile
                pass
    return total


# -- video.mp4 -----------------------------------------------------------------------
def write_recording_video(folder: str | Path,
                          decode: Callable[[bytes, int, int], NDArray[np.uint8]]) -> int:
    """Build ``video.mp4`` from ``frames.bin`` (each record decoded by ``decode(record,
    width, height)`` -> (H, W, 3) uint8 RGB of the camera's size: the gateway parses
    the ``Frame`` and decodes its image, cropped to the session's optics' crop when
    it had one) at the camera's fps, so that the folder is a case a QA job takes
    (camera.json's optics, which have no crop, applied); returns the frames written.
    Written to a temporary file, then renamed."""
    p = Path(folder)
    k, fps, _ = read_scope(p / CAMERA_JSON)
    tmp = p / (VIDEO_MP4 + ".tmp.mp4")
    try:
        n = write_video(tmp, (decode(r, k.width, k.height)
                              for r in iter_frame_records(p / FRAMES_BIN)),
                        fps, k.width, k.height)
        os.replace(tmp, p / VIDEO_MP4)
    finally:
        tmp.unlink(missing_ok=True)
    return n


# -- the recorded results ------------------------------------------------------------
def _complete_lines(path: Path) -> list[str]:
    """The lines of ``path`` that end with a newline (a last line cut short by a
    writer that died is left out)."""
    if not path.is_file():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    return lines[:-1]  # after the last "\n": "" or an incomplete line


def read_recorded_poses(folder: str | Path) -> dict[int, tuple[float, Pose]]:
    """Frame index -> (t s, camera-to-CT pose) of the recording's ``poses.tum``,
    paired line by line with ``frames.jsonl`` (both appended per frame; a
    truncated last line is left out)."""
    p = Path(folder)
    poses = [s for s in _complete_lines(p / POSES_TUM) if s.strip() and not s.startswith("#")]
    records = [s for s in _complete_lines(p / FRAMES_JSONL) if s.strip()]
    out: dict[int, tuple[float, Pose]] = {}
    for lineno, (line, rec) in enumerate(zip(poses, records, strict=False), start=1):
        try:
            v = [float(x) for x in line.split()]
            frame = int(json.loads(rec)["frame"])
            if len(v) != 8:
                raise ValueError(f"{len(v)} values")
            q = np.array([v[7], v[4], v[5], v[6]])
            out[frame] = (v[0], Pose.from_quaternion(np.asarray(v[1:4]), q / np.linalg.norm(q)))
        except (ValueError, KeyError, TypeError) as e:
            raise InvalidRecording(f"{p / POSES_TUM}: pose {lineno}: {e}") from None
    return out
