"""Recorded ``Track`` sessions (``OpenSession.options.record``): the gateway's writer
of the folder format of :mod:`breathvl.io.recording`, its disk quota, and the
folder look-ups the REST routes share.

A :class:`Recording` is written on its stream's thread: the map, camera and
``recording.json`` when the session opens, then per tracked frame the frame as
sent, its proposal, its pose and its ``frames.jsonl`` record, reserved against the
:class:`RecordingQuota` together and written together. When the quota is reached
or the disk is full (``ENOSPC``) the recording stops (its files cut back to the
last complete frame) and says why; tracking goes on. A resumed session continues
its recording from the checkpoint's position (:meth:`Recording.position`): the
files are cut back to what the checkpoint covers, so that the frames sent again
are not recorded twice.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

from google.protobuf import json_format
from google.protobuf.message import DecodeError

from breathvl.airway.io import save_map
from breathvl.airway.map import AirwayMap
from breathvl.io.case import FrameEstimate, write_scope
from breathvl.io.recording import (
    APPENDED_FILES,
    CAMERA_JSON,
    FRAMES_BIN,
    FRAMES_JSONL,
    POSES_TUM,
    PROPOSALS_JSONL,
    VIDEO_MP4,
    InvalidRecording,
    RecordingInfo,
    folder_bytes,
    frame_record,
    is_recording_id,
    iter_frame_records,
    read_recording_info,
    write_recording_info,
    write_recording_video,
    write_track_summary,
)
from breathvl.io.tum import TUM_HEADER, tum_line
from breathvl_wire.tracking import pose_update_record
from breathvl_wire.v1 import common_pb2, tracking_pb2
from services.common import wire
from services.common.patients import patient_tag

log = logging.getLogger("breathvl.gateway.recordings")

MIB = 1024 * 1024
RECORDINGS = "recordings"


def recordings_root(data_dir: Path) -> Path:
    return Path(data_dir) / RECORDINGS


class RecordingQuota:
    """The disk the recordings under ``root`` may take together (bytes), shared by
    the gateway's recordings (thread-safe). :meth:`refresh` measures the folder
    (a new recording does, so deleted recordings give their room back);
    :meth:`reserve` takes room for bytes about to be written."""

    def __init__(self, root: Path, limit_bytes: int) -> None:
        self.root = Path(root)
        self.limit_bytes = int(limit_bytes)
        self.used = 0
        self._lock = threading.Lock()

    def refresh(self) -> int:
        used = folder_bytes(self.root)
        with self._lock:
            self.used = used
        return used

    @property
    def full(self) -> bool:
        with self._lock:
            return self.used >= self.limit_bytes

    def reserve(self, n: int) -> bool:
        """Take ``n`` bytes; False (nothing taken) when they do not fit."""
        with self._lock:
            if self.used + n > self.limit_bytes:
                return False
            self.used += n
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self.used = max(0, self.used - n)

    def describe(self) -> str:
        return f"{self.limit_bytes / MIB:g} MiB (BREATHVL_RECORDING_QUOTA_MB)"


def frame_estimate(msg: tracking_pb2.PoseUpdate, proposal: dict[str, Any] | None
                   ) -> FrameEstimate:
    """The ``frames.jsonl`` record of a PoseUpdate, as the client's
    ``TrackCollector`` writes it (``proposal``: the one that reached this frame;
    :func:`breathvl_wire.tracking.pose_update_record`, validated)."""
    return FrameEstimate.model_validate(pose_update_record(msg, proposal))


def read_frames_bin(path: str | Path) -> Iterator[tracking_pb2.Frame]:
    """The recorded frames of a ``frames.bin`` (``Frame``: image as sent, index,
    timestamp); InvalidRecording for a record that is not one."""
    for i, data in enumerate(iter_frame_records(path)):
        try:
            yield tracking_pb2.Frame.FromString(data)
        except DecodeError as e:
            raise InvalidRecording(f"{path}: record {i} is not a Frame ({e})") from None


class Recording:
    """One session's recording folder, being written (see the module docstring)."""

    def __init__(self, folder: Path, info: RecordingInfo, quota: RecordingQuota,
                 offsets: dict[str, int]) -> None:
        self.folder = folder
        self.info = info
        self.quota = quota
        self.offsets = dict(offsets)  # per appended file: its length after the last frame
        self._files: dict[str, IO[bytes]] = {}
        for name in APPENDED_FILES:
            f = (folder / name).open("r+b" if (folder / name).exists() else "w+b")
            f.truncate(self.offsets.get(name, 0))
            f.seek(0, os.SEEK_END)
            self._files[name] = f
        self.offsets = {name: f.tell() for name, f in self._files.items()}

    @property
    def id(self) -> str:
        return self.info.recording_id

    @property
    def active(self) -> bool:
        return self.info.state == "recording"

    # -- opening -------------------------------------------------------------------
    @classmethod
    def start(cls, root: Path, quota: RecordingQuota, *, session_id: str, patient_id: str,
              version: int, method: str, schedule: str, amap: AirwayMap,
              open_msg: tracking_pb2.OpenSession) -> Recording:
        """Create the folder of a new recording. Raises RecordingRefused when the
        quota is already reached or the disk is full."""
        quota.refresh()
        if quota.full:
            raise RecordingRefused(f"the session is not recorded: the recordings' quota "
                                   f"of {quota.describe()} is reached")
        rid = uuid.uuid4().hex
        folder = root / rid
        k = wire.intrinsics_from_proto(open_msg.camera)
        # a real scope's optics, less the crop: video.mp4 holds the cropped frames
        optics = None
        if open_msg.HasField("optics"):
            optics = replace(wire.optics_from_proto(open_msg.optics, k.width, k.height),
                             crop=None)
        info = RecordingInfo(
            recording_id=rid, session_id=session_id, patient_id=patient_id,
            map_version=version, method=method, schedule=schedule, fps=float(open_msg.fps),
            open=json_format.MessageToDict(open_msg, preserving_proto_field_name=True),
            created=time.time())
        try:
            folder.mkdir(parents=True)
            save_map(folder, amap)
            write_scope(folder / CAMERA_JSON, k, open_msg.fps, optics)
            (folder / POSES_TUM).write_text(TUM_HEADER + "\n")
            write_recording_info(folder, info)
            rec = cls(folder, info, quota, {POSES_TUM: (folder / POSES_TUM).stat().st_size})
        except OSError as e:
            shutil.rmtree(folder, ignore_errors=True)
            raise RecordingRefused(f"the session is not recorded: {_why(e)}") from None
        quota.refresh()
        log.info("recording started", extra={"recording": rid, "session": session_id,
                                             "patient": patient_tag(patient_id)})
        return rec

    @classmethod
    def resume(cls, root: Path, quota: RecordingQuota, state: dict[str, Any]) -> Recording:
        """The recording of a resumed session, cut back to the checkpoint's
        :meth:`position`. Raises RecordingRefused when its folder is gone."""
        rid = str(state.get("recording_id", ""))
        folder = root / rid
        if not is_recording_id(rid) or not folder.is_dir():
            raise RecordingRefused(f"the resumed session's recording {rid} is gone "
                                   "(deleted?): the rest of the session is not recorded")
        try:
            info = read_recording_info(folder)
        except InvalidRecording as e:
            raise RecordingRefused(f"the resumed session's recording is unreadable: {e}"
                                   ) from None
        offsets = {k: int(v) for k, v in dict(state.get("offsets", {})).items()}
        info.frames = int(state.get("frames", 0))
        info.bytes = int(state.get("bytes", 0))
        if info.state == "stopped" or state.get("stopped"):
            info.state = "stopped"
            info.stop_reason = state.get("stop_reason") or info.stop_reason
        else:
            info.state, info.closed = "recording", None
        (folder / VIDEO_MP4).unlink(missing_ok=True)  # rebuilt when it closes
        quota.refresh()
        rec = cls(folder, info, quota, offsets)
        write_recording_info(folder, info)
        return rec

    def position(self) -> dict[str, Any]:
        """What the session's checkpoint keeps of the recording."""
        return {"recording_id": self.id, "offsets": dict(self.offsets),
                "frames": self.info.frames, "bytes": self.info.bytes,
                "stopped": self.info.state == "stopped", "stop_reason": self.info.stop_reason}

    # -- per frame -----------------------------------------------------------------
    def add(self, frame: tracking_pb2.Frame, pose: tracking_pb2.PoseUpdate,
            proposal: common_pb2.SemanticProposal | None) -> str | None:
        """Record one tracked frame (as sent), its proposal and its pose. Returns a
        message when the recording stopped with this frame (quota, disk full), else
        None; a stopped recording takes nothing more."""
        if not self.active:
            return None
        proposal_dict = None if proposal is None else wire.proposal_to_dict(proposal)
        chunks: dict[str, bytes] = {
            FRAMES_BIN: frame_record(frame.SerializeToString()),
            POSES_TUM: (tum_line(pose.timestamp, wire.pose_from_proto(pose.pose)) + "\n"
                        ).encode(),
            FRAMES_JSONL: (frame_estimate(pose, proposal_dict).model_dump_json() + "\n"
                           ).encode()}
        if proposal_dict is not None:
            # a line of proposals.jsonl: the frame it reached, SemanticProposal.to_dict()
            chunks[PROPOSALS_JSONL] = (json.dumps({"frame": int(pose.frame), **proposal_dict},
                                                  allow_nan=False) + "\n").encode()
        n = sum(len(c) for c in chunks.values())
        if not self.quota.reserve(n):
            return self.stop(f"the recordings' quota of {self.quota.describe()} is reached")
        try:
            for name, data in chunks.items():
                f = self._files[name]
                f.write(data)
                f.flush()
        except OSError as e:
            self.quota.release(n)
            return self.stop(_why(e))
        for name, data in chunks.items():
            self.offsets[name] += len(data)
        self.info.frames += 1
        self.info.bytes += n
        return None

    def stop(self, reason: str) -> str:
        """Stop recording (the files cut back to the last complete frame)."""
        self._cut_back()
        self.info.state = "stopped"
        self.info.stop_reason = reason
        self.info.closed = time.time()
        try:
            write_recording_info(self.folder, self.info)
        except OSError as e:
            log.warning("recording.json not updated", extra={"recording": self.id,
                                                             "reason": _why(e)})
        log.warning("recording stopped", extra={"recording": self.id, "reason": reason,
                                                "frames": self.info.frames})
        return f"recording {self.id} stopped after {self.info.frames} frames: {reason}; " \
               "tracking goes on"

    def _cut_back(self) -> None:
        for name, f in self._files.items():
            try:
                f.truncate(self.offsets[name])
                f.seek(0, os.SEEK_END)
            except OSError:
                pass

    # -- closing -------------------------------------------------------------------
    def detach(self) -> None:
        """Close the files and write nothing more (another stream resumed the
        session and continues the recording)."""
        for f in self._files.values():
            try:
                f.close()
            except OSError:
                pass

    def close(self, state: str, summary: dict[str, Any]) -> None:
        """Close the files, write ``track.json`` and ``recording.json`` (``state``:
        ``complete`` or ``interrupted``; a stopped recording stays stopped) and build
        ``video.mp4`` (an interrupted one gets it when it is downloaded: it may be
        resumed)."""
        self.detach()
        if self.info.state == "recording":
            self.info.state = "complete" if state == "complete" else "interrupted"
            self.info.closed = time.time()
        try:
            write_track_summary(self.folder, {**summary, "recording_id": self.id,
                                              "state": self.info.state,
                                              "stop_reason": self.info.stop_reason,
                                              "frames_recorded": self.info.frames})
            write_recording_info(self.folder, self.info)
            if self.info.state != "interrupted":  # else on download (or after a resume)
                build_video(self.folder)
        except (OSError, InvalidRecording) as e:
            log.warning("recording not closed cleanly (video.mp4 is built on demand)",
                        extra={"recording": self.id, "reason": str(e)})
        log.info("recording closed", extra={"recording": self.id, "state": self.info.state,
                                            "frames": self.info.frames})


class RecordingRefused(Exception):
    """A recording that cannot start or continue; the message is for the stream."""


def _why(e: OSError) -> str:
    if e.errno == errno.ENOSPC:
        return "the disk is full"
    return f"writing failed ({e.strerror or e})"


def recorded_crop(folder: Path) -> tuple[int, int, int, int] | None:
    """The crop of the recorded session's optics (``recording.json``'s ``open``),
    None without one."""
    try:
        opened = json_format.ParseDict(read_recording_info(folder).open,
                                       tracking_pb2.OpenSession(), ignore_unknown_fields=True)
    except json_format.ParseError as e:
        raise InvalidRecording(f"{folder}: recording.json's open is not an OpenSession "
                               f"({e})") from None
    if not opened.optics.HasField("crop"):
        return None
    c = opened.optics.crop
    return int(c.x), int(c.y), int(c.width), int(c.height)


def build_video(folder: Path) -> int:
    """Build ``video.mp4`` from ``frames.bin`` (the client's frames decoded; cropped
    to the session's ``optics.crop`` when it had one, as the gateway tracked them:
    camera.json's optics have no crop then)."""
    crop = recorded_crop(folder)

    def decode(record: bytes, width: int, height: int) -> Any:
        try:
            f = tracking_pb2.Frame.FromString(record)
        except DecodeError as e:
            raise InvalidRecording(f"{folder / FRAMES_BIN}: a record is not a Frame ({e})"
                                   ) from None
        if crop is not None:
            return wire.decode_image_cropped(f.image, crop)
        return wire.decode_image(f.image, width, height)

    return write_recording_video(folder, decode)


def recording_folder(root: Path, recording_id: str) -> Path | None:
    """The folder of ``recording_id`` under ``root``, None when there is none (an id
    that is no recording id never names a path)."""
    if not is_recording_id(recording_id):
        return None
    folder = root / recording_id
    return folder if (folder / "recording.json").is_file() else None


def effective_info(folder: Path, stale_after_s: float) -> RecordingInfo:
    """``recording.json``, with a recording whose gateway died (still ``recording``
    and unwritten for ``stale_after_s``, the checkpoint TTL: no resume can continue
    it) as ``interrupted``, its frames counted from ``frames.bin``."""
    info = read_recording_info(folder)
    if info.state == "recording":
        newest = max((p.stat().st_mtime for p in folder.iterdir() if p.is_file()),
                     default=info.created)
        if time.time() - newest > stale_after_s:
            info.state = "interrupted"
            frames = folder / FRAMES_BIN
            info.frames = sum(1 for _ in iter_frame_records(frames)) if frames.is_file() else 0
            info.bytes = folder_bytes(folder)
    return info
