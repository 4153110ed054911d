"""Tracker rules: relocalization, the initial pose, bad frames."""

from __future__ import annotations

import numpy as np

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.registration.options import RegistrationOptions
from breathvl.semantic.consistency import REASON_UNREACHABLE
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.methods import get_method
from breathvl.tracking.paper_methods import RegistrationStrategy
from breathvl.tracking.tracker import Tracker, TrackerSettings, initial_pose, local_tracker


class _FlatDepth:
    name = "flat"

    def estimate(self, frame: np.ndarray) -> np.ndarray:
        return np.ones(frame.shape[:2], dtype=np.float32)


def _proposal(branch: str) -> SemanticProposal:
    return SemanticProposal(branch=branch, insertion_depth=0.5, landmarks=(), description="",
                            confidence=0.9, frame=0, latency_ms=1.0, backend="test")


def _tracker(small_map: AirwayMap, after: int) -> Tracker:
    k = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)
    # 90 evaluations: PowellOptimizer's default before RegistrationOptions held the budget
    registration = RegistrationOptions(max_evaluations=90)
    return local_tracker(small_map, k, get_method("fam"), _FlatDepth(),  # type: ignore[arg-type]
                         settings=TrackerSettings(relocalize_after=after,
                                                  registration=registration))


def _strategy(t: Tracker) -> RegistrationStrategy:
    assert isinstance(t.strategy, RegistrationStrategy)
    return t.strategy


def test_two_agreeing_unreachable_proposals_relocalize(small_map: AirwayMap) -> None:
    t = _tracker(small_map, after=2)
    assert not _strategy(t).relocalize(_proposal("RMB"), REASON_UNREACHABLE)
    assert _strategy(t).relocalize(_proposal("RMB"), REASON_UNREACHABLE)
    # the streak restarts after a relocalization
    assert not _strategy(t).relocalize(_proposal("RMB"), REASON_UNREACHABLE)


def test_disagreeing_or_other_rejections_do_not_relocalize(small_map: AirwayMap) -> None:
    t = _tracker(small_map, after=2)
    assert not _strategy(t).relocalize(_proposal("RMB"), REASON_UNREACHABLE)
    assert not _strategy(t).relocalize(_proposal("LMB"), REASON_UNREACHABLE)  # RMB-LMB: two edges
    assert not _strategy(t).relocalize(_proposal("LMB"), "low_confidence")   # resets the streak
    assert not _strategy(t).relocalize(_proposal("LMB"), REASON_UNREACHABLE)
    assert not _strategy(_tracker(small_map, after=0)).relocalize(_proposal("RMB"), REASON_UNREACHABLE)


def test_initial_pose_looks_down_the_trachea(small_map: AirwayMap) -> None:
    pose = initial_pose(small_map.tree)
    np.testing.assert_allclose(pose.forward, [0.0, 0.0, -1.0], atol=1e-9)  # trachea runs along -z
    np.testing.assert_allclose(pose.position, [0.0, 0.0, 38.0], atol=1e-9)  # 5 % of 40 mm in


def test_a_bad_frame_is_refused_and_changes_nothing(small_map: AirwayMap) -> None:
    import pytest

    from breathvl.errors import BadFrame

    t = _tracker(small_map, after=2)
    before = t.state.pose
    with pytest.raises(BadFrame, match="64x64"):
        t.process(np.zeros((48, 64, 3), dtype=np.uint8), 0, 0.0)
    with pytest.raises(BadFrame, match="uint8"):
        t.process(np.zeros((64, 64, 3), dtype=np.float32), 0, 0.0)  # type: ignore[arg-type]
    assert t.state.pose is before


def test_a_frame_without_structure_holds_the_pose(small_map: AirwayMap) -> None:
    t = _tracker(small_map, after=2)
    before = t.state.pose
    u = t.process(np.full((64, 64, 3), 128, dtype=np.uint8), 0, 0.0)
    assert str(u.status) == "held:no-structure" and u.status.held
    assert u.pose is before and u.cost is None
