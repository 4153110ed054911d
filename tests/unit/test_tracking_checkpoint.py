"""Tracker checkpoints (Tracker.checkpoint / restore): a session continued from a
checkpoint, through JSON, gives the same poses as one never interrupted; a
checkpoint that does not fit is refused and changes nothing."""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.errors import InvalidCheckpoint
from breathvl.geometry import Pose
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.tracking.methods import get_method
from breathvl.tracking.schedule import ReplaySchedule
from breathvl.tracking.tracker import Tracker, initial_pose, local_tracker
from tests.unit.test_tracking_navigator import K, _FixedBackend, _shaded

FRAMES = 8
CUT = 4  # the checkpoint is taken after frame CUT - 1


def _tracker(amap: AirwayMap, method: str) -> Tracker:
    return local_tracker(amap, K, get_method(method), ShadingDepthEstimator(K),
                         schedule=ReplaySchedule(_FixedBackend(), every=2, delay=1))


def _frames(amap: AirwayMap) -> list[np.ndarray]:
    start = initial_pose(amap.tree)
    return [_shaded(amap, Pose(start.rotation, start.position + np.array([0.0, 0.0, -1.5 * i])))
            for i in range(FRAMES)]


@pytest.mark.parametrize("method", ["navigator", "breath-vl"])
def test_a_restored_tracker_continues_exactly_as_the_uninterrupted_one(
        small_map: AirwayMap, method: str) -> None:
    frames = _frames(small_map)
    whole = _tracker(small_map, method)
    expected = [whole.process(f, i, i / 15).pose for i, f in enumerate(frames)]
    whole.close()

    first = _tracker(small_map, method)
    for i in range(CUT):
        first.process(frames[i], i, i / 15)
    saved: dict[str, Any] = json.loads(json.dumps(first.checkpoint()))
    first.close()

    resumed = _tracker(small_map, method)
    resumed.restore(saved)
    got = [resumed.process(frames[i], i, i / 15).pose for i in range(CUT, FRAMES)]
    resumed.close()
    for a, b in zip(got, expected[CUT:], strict=True):
        np.testing.assert_array_equal(a.matrix, b.matrix)


def test_a_checkpoint_of_another_method_or_map_is_refused_and_changes_nothing(
        small_map: AirwayMap) -> None:
    frames = _frames(small_map)
    nav = _tracker(small_map, "navigator")
    for i in range(3):
        nav.process(frames[i], i, i / 15)
    saved = json.loads(json.dumps(nav.checkpoint()))
    nav.close()

    fresh = _tracker(small_map, "navigator")
    before = json.dumps(fresh.checkpoint())
    paper = _tracker(small_map, "breath-vl")
    with pytest.raises(InvalidCheckpoint, match="method 'navigator'"):
        paper.restore(saved)
    with pytest.raises(InvalidCheckpoint, match="another airway map"):
        fresh.restore(dict(saved, tree="0" * 16))
    with pytest.raises(InvalidCheckpoint, match="format"):
        fresh.restore(dict(saved, format=99))
    two = base64.b64encode(np.array([1.0, 2.0]).tobytes()).decode()
    short = dict(saved, method_state=dict(saved["method_state"], belief=two))
    with pytest.raises(InvalidCheckpoint, match="2 places"):
        fresh.restore(short)
    with pytest.raises(InvalidCheckpoint, match="malformed"):
        fresh.restore(dict(saved, pose=[[1.0]]))
    broken = dict(saved, history={"branches": []})
    with pytest.raises(InvalidCheckpoint, match="malformed"):
        fresh.restore(broken)
    assert json.dumps(fresh.checkpoint()) == before
    fresh.close()
    paper.close()
