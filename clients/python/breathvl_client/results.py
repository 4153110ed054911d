"""From the ``Track`` stream's answers to a result folder.

:class:`TrackCollector` takes every ``TrackResponse`` in the order received and
keeps what ``breathvl track`` would have written for the same frames:

* ``poses.tum``: one camera-to-CT pose (mm, s) per tracked frame, in frame order;
* ``frames.jsonl``: one record per tracked frame (:mod:`breathvl_wire.records`, as
  ``breathvl track`` writes it: ``t``, ``frame``, ``branch``, ``insertion_depth``,
  ``landmarks``, ``semantic_valid``, ``status``, ``cost``, ``timing_ms`` = the PoseUpdate's
  ``latency_ms`` per stage, the ``proposal`` that arrived just before the pose,
  as ``SemanticProposal.to_dict()``, and ``tracking_state``, ``confidence``,
  ``position_spread_mm``, null when the method does not estimate them);
* ``track.json``: counts (frames tracked, sent, dropped, rejected, proposals),
  frames per second achieved (``fps``: from the first frame sent to the end;
  ``fps_steady``: from the first pose to the last, without the session's warm-up),
  ``tracking_states`` (frames per tracking state; null when the method does not
  estimate it), the frame errors, the last session status and the per-stage latency
  percentiles (ms), plus ``roundtrip``: the client's time from sending a frame to
  receiving its pose.

A frame the gateway dropped or rejected (``FrameError``) has no pose of its own.
As the navigation UI would, the result holds the previous frame's pose for it:
its record has the status ``held:<code>`` (``held:frame-dropped``,
``held:bad-frame``), the previous branch and depth, no landmarks, no cost, no
timing and no tracking state, so that ``poses.tum`` keeps one line per frame, in
frame order (what ``breathvl eval`` expects). A frame before the first pose has
nothing to hold and is left out. Records are written in frame order whatever order the answers came in
(a drop is answered at once, before the poses of the frames waiting before it).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from breathvl_wire.poses import WirePose, pose_from_proto
from breathvl_wire.records import (
    TUM_HEADER,
    count_tracking_states,
    held_record,
    is_held,
    record_line,
    tum_line,
)
from breathvl_wire.tracking import pose_update_record, proposal_to_dict
from breathvl_wire.v1 import tracking_pb2

Record = dict[str, Any]
"""A ``frames.jsonl`` record (:func:`breathvl_wire.records.frame_record`)."""

DROPPED = "FRAME_DROPPED"
MAX_LISTED_ERRORS = 200
"""``track.json`` lists at most this many frame errors (all are counted)."""
LATENCY_STATS = ("p50", "p95", "p99", "mean", "max")
"""The statistics of each latency list in ``track.json`` (ms; non-finite values left
out; None when none is left)."""


@dataclass(frozen=True)
class FrameErrorRecord:
    """A ``FrameError``: the frame index, its code, the gateway's message and the
    frame's timestamp as sent (s; None when unknown)."""

    frame: int
    code: str
    message: str
    t: float | None = None


@dataclass
class TrackCollector:
    """Accumulates a stream's answers; not thread-safe (one reader thread).

    Attributes:
        timestamps: (N,) s, of each tracked frame, in order received.
        poses: camera-to-CT poses of the tracked frames.
        frames: their ``frames.jsonl`` records (dicts, in the file's field order).
        errors: every FrameError, in order received.
        proposals: SemanticProposals received.
        statuses: every SessionStatus, as dicts, in order received.
        latency_ms: per stage, the PoseUpdates' latencies (ms).
        roundtrip_ms: per tracked frame, send to pose (ms), when the send time is known.
        received_at: per tracked frame, the monotonic time (s) its pose arrived.
    """

    timestamps: list[float] = field(default_factory=list)
    poses: list[WirePose] = field(default_factory=list)
    frames: list[Record] = field(default_factory=list)
    errors: list[FrameErrorRecord] = field(default_factory=list)
    proposals: int = 0
    statuses: list[dict[str, Any]] = field(default_factory=list)
    latency_ms: dict[str, list[float]] = field(default_factory=dict)
    roundtrip_ms: list[float] = field(default_factory=list)
    received_at: list[float] = field(default_factory=list)
    pending_proposal: dict[str, Any] | None = None

    def add(self, response: tracking_pb2.TrackResponse, received_at: float | None = None,
            sent_at: float | None = None, frame_timestamp: float | None = None) -> str:
        """Take one response; returns its kind (``pose``, ``proposal``, ``status``,
        ``error`` or ``""`` for an empty one). ``received_at`` and ``sent_at`` are
        monotonic times in s (the round trip of a pose); ``frame_timestamp`` is the
        timestamp (s) the answered frame was sent with (for a FrameError's hold)."""
        kind = response.WhichOneof("response") or ""
        if kind == "pose":
            if not self._add_pose(response.pose):
                return "error"
            if received_at is not None:
                self.received_at.append(received_at)
                if sent_at is not None:
                    self.roundtrip_ms.append((received_at - sent_at) * 1000.0)
        elif kind == "proposal":
            self.proposals += 1
            # a proposal is attached to the pose that follows it (the first frame it
            # reached); a second one before that pose replaces the first
            self.pending_proposal = proposal_to_dict(response.proposal)
        elif kind == "status":
            self.statuses.append(status_to_dict(response.status))
        elif kind == "error":
            e = response.error
            self.errors.append(FrameErrorRecord(int(e.frame), e.code, e.message,
                                                frame_timestamp))
        return kind

    def _add_pose(self, msg: tracking_pb2.PoseUpdate) -> bool:
        """Keep a pose; False (and a BAD_POSE frame error) when it is unusable (its
        pose or its tracking quality)."""
        try:
            pose = pose_from_proto(msg.pose)
            record = pose_update_record(msg, self.pending_proposal)
        except ValueError as e:
            self.errors.append(FrameErrorRecord(int(msg.frame), "BAD_POSE", str(e),
                                                float(msg.timestamp)))
            return False
        self.pending_proposal = None
        for k, v in msg.latency_ms.items():
            self.latency_ms.setdefault(k, []).append(float(v))
        self.timestamps.append(float(msg.timestamp))
        self.poses.append(pose)
        self.frames.append(record)
        return True

    def forget_after(self, frame: int) -> int:
        """Forget the poses and frame errors of the frames after ``frame`` (a resumed
        session tracks them again); returns how many poses were forgotten."""
        keep = [i for i, f in enumerate(self.frames) if f["frame"] <= frame]
        dropped = len(self.frames) - len(keep)
        self.timestamps = [self.timestamps[i] for i in keep]
        self.poses = [self.poses[i] for i in keep]
        self.frames = [self.frames[i] for i in keep]
        self.received_at = [self.received_at[i] for i in keep if i < len(self.received_at)]
        self.errors = [e for e in self.errors if e.frame <= frame]
        self.pending_proposal = None
        return dropped

    # -- the result folder -----------------------------------------------------------
    def records(self) -> tuple[list[float], list[WirePose], list[Record]]:
        """Timestamps (s), poses and ``frames.jsonl`` records in frame order, with
        the previous pose held for every frame that got a FrameError."""
        tracked = {f["frame"]: (t, p, f) for t, p, f in
                   zip(self.timestamps, self.poses, self.frames, strict=True)}
        failed = {e.frame: e for e in self.errors if e.frame not in tracked}
        ts: list[float] = []
        poses: list[WirePose] = []
        recs: list[Record] = []
        for k in sorted({*tracked, *failed}):
            e = failed.get(k)
            if k in tracked:
                t, pose, rec = tracked[k]
            elif recs and e is not None and e.t is not None:
                t, pose = e.t, poses[-1]
                rec = held_record(t, k, recs[-1], e.code)
            else:
                continue
            ts.append(t)
            poses.append(pose)
            recs.append(rec)
        return ts, poses, recs

    # -- counts --------------------------------------------------------------------
    @property
    def dropped(self) -> int:
        return sum(e.code == DROPPED for e in self.errors)

    @property
    def rejected(self) -> int:
        """Frame errors other than drops."""
        return len(self.errors) - self.dropped

    @property
    def branch(self) -> str | None:
        """The branch of the last pose."""
        return self.frames[-1]["branch"] if self.frames else None

    @property
    def session(self) -> dict[str, Any] | None:
        """The last SessionStatus."""
        return self.statuses[-1] if self.statuses else None

    @property
    def steady_fps(self) -> float | None:
        """Poses per second from the first pose to the last: the rate without the
        session's warm-up (the first frame waits for the map, the atlas...)."""
        t = self.received_at
        if len(t) < 2 or t[-1] <= t[0]:
            return None
        return (len(t) - 1) / (t[-1] - t[0])

    def summary(self, wall_s: float, frames_sent: int, **extra: Any) -> dict[str, Any]:
        """The content of ``track.json``.

        Args:
            wall_s: s from the first frame sent to the stream's end.
            frames_sent: frames the client sent.
            extra: further keys (patient, method, schedule, gateway, stream_error...).
        """
        codes: dict[str, int] = {}
        for e in self.errors:
            codes[e.code] = codes.get(e.code, 0) + 1
        timing = {k: summarize_values(v, LATENCY_STATS) for k, v in self.latency_ms.items()}
        if self.roundtrip_ms:
            timing["roundtrip"] = summarize_values(self.roundtrip_ms, LATENCY_STATS)
        return {
            **extra,
            "frames": len(self.frames),
            "frames_sent": frames_sent,
            "frames_dropped": self.dropped,
            "frames_rejected": self.rejected,
            "errors": codes,
            "frame_errors": [e.__dict__ for e in self.errors[:MAX_LISTED_ERRORS]],
            "proposals": self.proposals,
            "semantic_valid": sum(bool(f["semantic_valid"]) for f in self.frames),
            "held": sum(is_held(f["status"]) for f in self.frames),
            "held_by_client": len(self.records()[2]) - len(self.frames),
            "tracking_states": count_tracking_states(self.frames),
            "fps": len(self.frames) / wall_s if wall_s > 0 else None,
            "fps_steady": self.steady_fps,
            "wall_s": wall_s,
            "timing_ms": timing,
            "session": self.session,
        }


def status_to_dict(s: tracking_pb2.SessionStatus) -> dict[str, Any]:
    return {"session_id": s.session_id, "state": s.state,
            "semantic_available": bool(s.semantic_available), "message": s.message,
            "frames_tracked": int(s.frames_tracked), "frames_dropped": int(s.frames_dropped),
            "frames_rejected": int(s.frames_rejected), "proposals": int(s.proposals),
            "map_version": int(s.map_version), "method": s.method,
            "last_frame": int(s.last_frame) if s.HasField("last_frame") else None,
            "map_orientation": s.map_orientation or None}


def summarize_values(values: Sequence[float], stats: Sequence[str]) -> dict[str, float | None]:
    """The statistics ``stats`` (``pNN``: numpy's linear percentile, ``mean``,
    ``max``) of the finite ``values``, None each when none is left (as
    ``breathvl.metrics.summary.summarize_values`` with ``finite_only``)."""
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {key: None for key in stats}
    out: dict[str, float | None] = {}
    for key in stats:
        if key == "mean":
            out[key] = float(a.mean())
        elif key == "max":
            out[key] = float(a.max())
        else:
            out[key] = float(np.percentile(a, int(key[1:])))
    return out


def write_result(folder: Path, timestamps: Sequence[float], poses: Sequence[WirePose],
                 records: Sequence[Record]) -> None:
    """``poses.tum`` and ``frames.jsonl`` as ``breathvl track`` writes them."""
    lines = [TUM_HEADER] + [tum_line(t, p.position, p.canonical_quaternion)
                            for t, p in zip(timestamps, poses, strict=True)]
    (folder / "poses.tum").write_text("\n".join(lines) + "\n")
    with open(folder / "frames.jsonl", "w", encoding="utf-8") as f:
        for r in records:
            f.write(record_line(r) + "\n")


def write_track_result(out: str | Path, collector: TrackCollector,
                       summary: dict[str, Any]) -> Path:
    """Write ``poses.tum`` and ``frames.jsonl`` (in frame order, with held poses for
    the frames that got an error; when a frame was tracked) and ``track.json`` into
    ``out``; returns ``out``."""
    p = Path(out)
    p.mkdir(parents=True, exist_ok=True)
    if collector.poses:
        write_result(p, *collector.records())
    (p / "track.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return p
