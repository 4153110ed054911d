"""The stack's poses held to the library's: ``breathvl track`` on the same case folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from breathvl.io.tum import read_tum
from breathvl.tracking.run import TrackOptions, track_case
from breathvl_wire.v1 import tracking_pb2
from services.common import wire


def assert_poses_are_breathvl_tracks(poses: list[tracking_pb2.PoseUpdate], case: Path,
                                     out: Path, method: str) -> list[dict[str, Any]]:
    """Track ``case`` with ``method`` in the library into ``out`` and assert the
    stack's ``poses`` are its poses (1e-6 mm), statuses, branches and costs, frame by
    frame; returns the library's ``frames.jsonl`` records."""
    track_case(case, out, TrackOptions(method=method))
    _, expected = read_tum(out / "poses.tum")
    records = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    for got, want, rec in zip(poses, expected, records, strict=True):
        np.testing.assert_allclose(wire.pose_from_proto(got.pose).matrix, want.matrix,
                                   atol=1e-6)
        assert got.status == rec["status"] and got.branch == rec["branch"]
        assert wire.finite_or_none(got.cost) == pytest.approx(rec["cost"], rel=1e-12)
    return records
