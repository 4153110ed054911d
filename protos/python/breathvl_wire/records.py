"""The result folder's lines: the ``frames.jsonl`` record of a tracked frame and the
``poses.tum`` line of its pose, as ``breathvl track``, the gateway's recordings and
``breathvl-client`` all write them.

A record is a plain dict with the fields of ``breathvl.io.case.FrameEstimate``, in
its order: ``t``, ``frame``, ``branch``, ``insertion_depth``, ``landmarks``
(``[{"name", "x", "y"}]``, px), ``semantic_valid``, ``status``, ``cost``,
``timing_ms`` (ms per stage, rounded to 3 decimals), ``proposal`` (the semantic
proposal that reached the frame, as ``SemanticProposal.to_dict()``),
``tracking_state``, ``confidence``, ``position_spread_mm`` (null for methods that do
not estimate them). The library validates it with that pydantic model and writes
it with ``model_dump_json``; :func:`record_line` writes the same bytes without
pydantic (for the client).

This module imports the standard library only (no protobuf, no numpy): the
library may use it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Protocol

SEMANTIC_ONLY = "semantic-only"
"""The status of a frame whose pose is the semantic proposal's (not registered)."""
HELD = "held"
TRACKING_STATES: tuple[str, ...] = ("tracking", "uncertain", "lost")
"""The values of a record's ``tracking_state``, in this order everywhere."""
TUM_HEADER = "# t tx ty tz qx qy qz qw (camera-to-world, mm, s)"
"""The first line of a ``poses.tum`` file."""


class NamedPoint(Protocol):
    """A landmark: a branch name and pixel coordinates (corner origin)."""

    @property
    def name(self) -> str: ...

    @property
    def x(self) -> float: ...

    @property
    def y(self) -> float: ...


def finite_or_none(v: float | None) -> float | None:
    """NaN and infinities (e.g. the cost of a frame that was not registered) as None."""
    return None if v is None or not math.isfinite(v) else float(v)


def landmark_dicts(landmarks: Iterable[NamedPoint]) -> list[dict[str, Any]]:
    """``[{"name", "x", "y"}]`` (px) of landmarks (anything with ``name``, ``x``,
    ``y``: a proto's repeated Landmark or ProposedLandmark, the library's
    detections)."""
    return [{"name": lm.name, "x": float(lm.x), "y": float(lm.y)} for lm in landmarks]


def frame_record(t: float, frame: int, branch: str | None, insertion_depth: float | None,
                 landmarks: Iterable[NamedPoint], semantic_valid: bool, status: str | None,
                 cost: float | None, timing_ms: Mapping[str, float],
                 proposal: Mapping[str, Any] | None,
                 quality: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``frames.jsonl`` record of one tracked frame (see the module docstring).

    Args:
        t, frame: the frame's timestamp (s) and index.
        branch, insertion_depth: where the pose is on the tree (an empty branch and a
            non-finite depth are null).
        landmarks: the frame's landmarks (px); a ``semantic-only`` frame with a
            proposal carries the proposal's instead.
        semantic_valid: the frame started from a semantic pose.
        status: ``ok``, ``semantic-only`` or ``held:<why>`` (empty: null).
        cost: the FAM cost at the pose (non-finite or None: null).
        timing_ms: ms per stage.
        proposal: the proposal that reached this frame, as
            ``SemanticProposal.to_dict()``, or None.
        quality: ``{"tracking_state", "confidence", "position_spread_mm"}``, or
            None for a method that does not estimate them.
    """
    if status == SEMANTIC_ONLY and proposal is not None:
        lms = [{"name": d["name"], "x": float(d["x"]), "y": float(d["y"])}
               for d in proposal["landmarks"]]
    else:
        lms = landmark_dicts(landmarks)
    q = quality or {}
    return {
        "t": float(t), "frame": int(frame), "branch": branch or None,
        "insertion_depth": finite_or_none(insertion_depth), "landmarks": lms,
        "semantic_valid": bool(semantic_valid), "status": status or None,
        "cost": finite_or_none(cost),
        "timing_ms": {k: round(float(v), 3) for k, v in timing_ms.items()},
        "proposal": None if proposal is None else dict(proposal),
        "tracking_state": q.get("tracking_state"), "confidence": q.get("confidence"),
        "position_spread_mm": q.get("position_spread_mm")}


def held_status(code: str) -> str:
    """The status of a frame held for a gateway ``FrameError`` code:
    ``FRAME_DROPPED`` -> ``held:frame-dropped``."""
    return f"{HELD}:{code.lower().replace('_', '-')}"


def held_record(t: float, frame: int, last: Mapping[str, Any], code: str) -> dict[str, Any]:
    """The record of a frame that got a FrameError ``code`` and holds the previous
    frame's pose: ``last``'s branch and depth, no landmarks, cost, timing, proposal
    or tracking state, status ``held:<code>``."""
    return frame_record(t, frame, last["branch"], last["insertion_depth"], (), False,
                        held_status(code), None, {}, None)


def is_held(status: str | None) -> bool:
    """Whether a status text (None or an unknown status: False) is a held frame."""
    if status is None:
        return False
    head, _, _ = status.partition(":")
    return head == HELD


def count_tracking_states(records: Sequence[Mapping[str, Any]]) -> dict[str, int] | None:
    """Frames per tracking state (every state, in :data:`TRACKING_STATES` order, 0
    included), or None when no record has one."""
    if all(r.get("tracking_state") is None for r in records):
        return None
    return {s: sum(r.get("tracking_state") == s for r in records) for s in TRACKING_STATES}


# -- the bytes ---------------------------------------------------------------------
def _float(v: float) -> str:
    """A float as pydantic's JSON writes it: the shortest repr, decimal from 1e-5 up
    to 1e16, else ``1.5e-7`` / ``1e+16``; NaN and infinities as null."""
    if not math.isfinite(v):
        return "null"
    r = repr(v)
    if "e" not in r:
        return r
    mantissa, exp = r.split("e")
    e = int(exp)
    if e == -5:  # Python writes 1.25e-05, pydantic 0.0000125
        sign = "-" if mantissa.startswith("-") else ""
        return f"{sign}0.0000{mantissa.lstrip('-').replace('.', '')}"
    return f"{mantissa}e{'+' if e > 0 else ''}{e}"


def to_json(value: Any) -> str:
    """Compact JSON of ``value`` (None, bool, int, float, str, lists, tuples and
    dicts with str keys), byte for byte as pydantic's ``model_dump_json`` writes the
    same values: no spaces, UTF-8 text unescaped, floats as :func:`_float`."""
    if value is None:
        return "null"
    if value is True:
        return "true"
    if value is False:
        return "false"
    if isinstance(value, int):
        return str(int(value))
    if isinstance(value, float):
        return _float(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, Mapping):
        return "{" + ",".join(f"{json.dumps(str(k), ensure_ascii=False)}:{to_json(v)}"
                              for k, v in value.items()) + "}"
    if isinstance(value, list | tuple):
        return "[" + ",".join(to_json(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def record_line(record: Mapping[str, Any]) -> str:
    """One line of ``frames.jsonl`` (without the newline)."""
    return to_json(record)


def tum_line(t: float, position: Iterable[float], quaternion_wxyz: Iterable[float]) -> str:
    """One pose as a line of a TUM file (no newline): ``t tx ty tz qx qy qz qw``
    (s, mm; the unit quaternion with w >= 0, as the caller gives it)."""
    w, x, y, z = quaternion_wxyz
    tx, ty, tz = position
    return f"{float(t):.9f} {tx:.9g} {ty:.9g} {tz:.9g} {x:.12g} {y:.12g} {z:.12g} {w:.12g}"
