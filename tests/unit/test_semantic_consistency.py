"""The consistency check δ_t, the semantic initial pose and the landmark weights c_i,
on hand-made trees whose answers are worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.airway.tree import Branch, CenterlineTree
from breathvl.errors import UnknownBranch
from breathvl.geometry import Pose
from breathvl.perception.base import LandmarkDetection
from breathvl.semantic.atlas import hop_matrix
from breathvl.semantic.consistency import (
    check_consistency,
    keep_landmarks,
    landmark_consistency_mask,
    semantic_initial_pose,
)
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import ProposedLandmark, SemanticProposal


def seg(a: tuple[float, float, float], b: tuple[float, float, float], n: int = 11
        ) -> np.ndarray:
    return np.asarray(a) + np.linspace(0.0, 1.0, n)[:, None] * (np.asarray(b) - np.asarray(a))


@pytest.fixture
def chain_tree() -> CenterlineTree:
    """Trachea -> RMB -> RIB -> RLL and Trachea -> LMB: RLL is 4 edges from LMB."""
    def br(name: str, parent: str | None, children: tuple[str, ...], gen: int,
           a: tuple[float, float, float], b: tuple[float, float, float]) -> Branch:
        return Branch(name, parent, children, gen, seg(a, b), np.full(11, 3.0))

    return CenterlineTree([
        br("Trachea", None, ("RMB", "LMB"), 0, (0, 0, 40), (0, 0, 0)),
        br("RMB", "Trachea", ("RIB",), 1, (0, 0, 0), (10, 0, -10)),
        br("LMB", "Trachea", (), 1, (0, 0, 0), (-10, 0, -10)),
        br("RIB", "RMB", ("RLL",), 2, (10, 0, -10), (10, 0, -25)),
        br("RLL", "RIB", (), 3, (10, 0, -25), (10, 0, -35)),
    ])


def proposal(branch: str | None = "RIB", confidence: float = 0.9, p: float = 0.5,
             rejected: str | None = None,
             landmarks: tuple[ProposedLandmark, ...] = ()) -> SemanticProposal:
    return SemanticProposal(branch=branch, insertion_depth=p, landmarks=landmarks,
                            description="", confidence=confidence, frame=7, latency_ms=1.0,
                            backend="test", rejected=rejected)


def test_valid_proposal_is_ok(chain_tree: CenterlineTree) -> None:
    r = check_consistency(proposal("RIB"), MotionContext(("Trachea", "RMB")), chain_tree)
    assert r.valid and r.reason == "ok"


def test_rejected_proposal_says_why(chain_tree: CenterlineTree) -> None:
    r = check_consistency(proposal(rejected="timeout"), MotionContext(("RMB",)), chain_tree)
    assert not r.valid and r.reason == "rejected:timeout"


@pytest.mark.parametrize("branch", ["RB11", None])
def test_branch_missing_from_the_tree_is_unknown(chain_tree: CenterlineTree,
                                                 branch: str | None) -> None:
    r = check_consistency(proposal(branch), None, chain_tree)
    assert not r.valid and r.reason == "unknown_branch"


def test_confidence_below_the_threshold_is_low(chain_tree: CenterlineTree) -> None:
    assert check_consistency(proposal(confidence=0.49), None, chain_tree).reason == \
        "low_confidence"
    assert check_consistency(proposal(confidence=0.5), None, chain_tree).valid
    assert check_consistency(proposal(confidence=0.7), None, chain_tree,
                             min_confidence=0.8).reason == "low_confidence"


def test_branch_too_many_edges_from_the_current_one_is_unreachable(
        chain_tree: CenterlineTree) -> None:
    # LMB -> Trachea -> RMB -> RIB: 3 edges
    ctx = MotionContext(("Trachea", "LMB"))
    assert check_consistency(proposal("RIB"), ctx, chain_tree).reason == "unreachable"
    assert check_consistency(proposal("RIB"), ctx, chain_tree, max_hops=3).valid
    # LMB -> Trachea -> RMB: 2 edges, the default limit
    assert check_consistency(proposal("RMB"), ctx, chain_tree).valid


def test_without_context_reachability_is_not_checked(chain_tree: CenterlineTree) -> None:
    assert check_consistency(proposal("RLL"), None, chain_tree).valid
    assert check_consistency(proposal("RLL"), MotionContext(), chain_tree).valid


def test_hop_matrix_counts_tree_edges(chain_tree: CenterlineTree) -> None:
    hops = hop_matrix(chain_tree)
    i = chain_tree.index
    assert hops[i("RLL"), i("LMB")] == 4 and hops[i("LMB"), i("RLL")] == 4
    assert hops[i("RMB"), i("LMB")] == 2
    for a in chain_tree.names:
        for b in chain_tree.names:
            assert hops[i(a), i(b)] == len(chain_tree.path_between(a, b)) - 1


def test_semantic_initial_pose_is_the_centerline_point_with_the_last_rotation(
        chain_tree: CenterlineTree) -> None:
    last = Pose(Rotation.from_euler("xyz", [10, -20, 35], degrees=True).as_matrix(),
                np.array([1.0, 2.0, 3.0]))
    pose = semantic_initial_pose(chain_tree, proposal("Trachea", p=0.25), last)
    np.testing.assert_allclose(pose.position, [0.0, 0.0, 30.0], atol=1e-12)
    np.testing.assert_array_equal(pose.rotation, last.rotation)
    pose = semantic_initial_pose(chain_tree, proposal("RIB", p=1.0), last)
    np.testing.assert_allclose(pose.position, [10.0, 0.0, -25.0], atol=1e-12)


def test_semantic_initial_pose_needs_a_known_branch(chain_tree: CenterlineTree) -> None:
    with pytest.raises(UnknownBranch):
        semantic_initial_pose(chain_tree, proposal(rejected="timeout"), Pose.identity())
    with pytest.raises(UnknownBranch):
        semantic_initial_pose(chain_tree, proposal("RB11"), Pose.identity())


DETECTIONS = [
    LandmarkDetection("RML", 100.0, 100.0, 0.9),   # proposal has RML 6 px away
    LandmarkDetection("RLL", 50.0, 50.0, 0.9),     # proposal has RLL 50 px away
    LandmarkDetection("RB6", 60.0, 140.0, 0.9),    # proposal lacks RB6
    LandmarkDetection("RUL", 100.0, 100.0, 0.9),   # proposal has RML, not RUL, there
    LandmarkDetection("RB6", 10.0, 10.0, 0.3, source="lumen"),
]
PROPOSED = (ProposedLandmark("RML", 103.6, 104.8), ProposedLandmark("RLL", 80.0, 90.0))


def test_landmark_mask_keeps_detections_the_proposal_confirms() -> None:
    mask = landmark_consistency_mask(DETECTIONS, proposal(landmarks=PROPOSED),
                                     max_distance_px=10.0)
    np.testing.assert_array_equal(mask, [1.0, 0.0, 0.0, 0.0, 1.0])
    mask = landmark_consistency_mask(DETECTIONS, proposal(landmarks=PROPOSED),
                                     max_distance_px=50.0)
    np.testing.assert_array_equal(mask, [1.0, 1.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("prop", [None, proposal(rejected="timeout")])
def test_landmark_mask_is_all_ones_without_a_valid_proposal(
        prop: SemanticProposal | None) -> None:
    np.testing.assert_array_equal(landmark_consistency_mask(DETECTIONS, prop, 10.0),
                                  np.ones(len(DETECTIONS)))
    assert landmark_consistency_mask([], prop, 10.0).shape == (0,)


def test_keep_landmarks_needs_visibility_times_consistency_above_half() -> None:
    dets = [LandmarkDetection("A", 0, 0, 0.6), LandmarkDetection("B", 0, 0, 0.4),
            LandmarkDetection("C", 0, 0, 0.9), LandmarkDetection("D", 0, 0, 0.5)]
    kept = keep_landmarks(dets, np.array([1.0, 1.0, 0.0, 1.0]))
    assert [d.name for d in kept] == ["A"]
    with pytest.raises(ValueError):
        keep_landmarks(dets, np.ones(3))
