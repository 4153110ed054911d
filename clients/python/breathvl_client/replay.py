"""Replaying a recording (:mod:`breathvl_client.recording`) through the ``Track`` stream.

The recorded frames (``frames.bin``, as the client sent them) go out as they are,
with their own indices and timestamps, as fast as the gateway answers
(``backpressure: "wait"``, so that none is dropped), in a session opened with the
recorded ``OpenSession`` (method, schedule, camera, fps, options, start; the map
version the recording used; not recorded again). With the ``replay`` schedule the
poses equal the recorded ones; :func:`compare_poses` says by how much they differ.
With the ``live`` schedule they are not expected to (:data:`LIVE_SCHEDULE_NOTE`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf import json_format

from breathvl_client.errors import UsageError
from breathvl_client.grpc_track import TrackConfig
from breathvl_client.recording import (
    CAMERA_JSON,
    PROPOSALS_JSONL,
    RecordingInfo,
    read_recorded_poses,
)
from breathvl_client.scope import read_scope
from breathvl_wire.poses import WirePose
from breathvl_wire.v1 import tracking_pb2

LIVE_SCHEDULE_NOTE = (
    "the recording's schedule is live: a live session's semantic proposals depend on "
    "when frames and answers arrive, so a replay's poses are not expected to match the "
    "recording's (a difference is no fault); for a reproducible recording track with "
    "--record --schedule replay")
"""What ``replay`` says of a live recording's pose difference."""


def poses_expected_to_match(folder: Path, schedule: str, proposals: int) -> bool:
    """Whether a replay of the recording in ``folder`` reproduces its poses: yes with
    the ``replay`` schedule (deterministic), and with the ``live`` one (or none given)
    only when no semantic proposal came, neither in the recording
    (``proposals.jsonl``) nor in the replay (``proposals``): a method without a
    semantic loop does not depend on timing."""
    if schedule == "replay":
        return True
    path = folder / PROPOSALS_JSONL
    recorded = path.is_file() and any(line.strip() for line in path.read_text().splitlines())
    return proposals == 0 and not recorded


def replay_config(folder: Path, info: RecordingInfo, max_pending_frames: int = 4
                  ) -> TrackConfig:
    """The session to replay ``folder`` in: its recorded OpenSession at its map
    version, not recorded, fast, ``backpressure: "wait"``."""
    try:
        opened = json_format.ParseDict(info.open, tracking_pb2.OpenSession())
    except json_format.ParseError as e:
        raise UsageError(f"{folder}: recording.json's open is not an OpenSession ({e})"
                         ) from None
    opened.map_version = info.map_version
    opened.resume_session_id = ""
    opened.options.record = False
    opened.options.backpressure = "wait"
    opened.options.max_pending_frames = max_pending_frames
    scope = read_scope(folder / CAMERA_JSON)  # the optics travel in `opened`
    return TrackConfig(patient_id=info.patient_id, camera=scope.camera, fps=scope.fps,
                       method=info.method, map_version=info.map_version,
                       schedule=info.schedule, fast=True,
                       max_pending_frames=max_pending_frames, open_session=opened)


@dataclass(frozen=True)
class PoseDifference:
    """The replay's poses against the recording's, over the frames both have.

    Attributes:
        frames: frames compared; missing: recorded frames the replay has no pose for.
        position_mm: the largest distance between the two camera centres, mm.
        rotation_deg: the largest angle between the two rotations, degrees.
    """

    frames: int
    missing: int
    position_mm: float | None
    rotation_deg: float | None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def compare_poses(folder: Path, frames: list[int], poses: list[WirePose]) -> PoseDifference:
    recorded = read_recorded_poses(folder)
    got = dict(zip(frames, poses, strict=True))
    common = sorted(set(recorded) & set(got))
    if not common:
        return PoseDifference(0, len(recorded), None, None)
    dp = max(float(np.linalg.norm(got[k].position - recorded[k].position)) for k in common)
    cosines = [(np.trace(got[k].rotation.T @ recorded[k].rotation) - 1.0) / 2.0
               for k in common]
    dr = max(float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))) for c in cosines)
    return PoseDifference(len(common), len(set(recorded) - set(got)), dp, dr)
