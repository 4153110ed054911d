"""The multi-hypothesis navigator (breathvl.tracking.navigator) on the Y airway, with a
registrar whose cost is the distance to a chosen pose, and end to end through
``local_tracker`` with the real registrar on frames shaded from the Y mesh."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose, rotation_angle
from breathvl.perception.base import Z_DEPTH_RESPONSE, DepthResponse, LandmarkDetection
from breathvl.perception.depth import ShadingDepthEstimator
from breathvl.perception.stage import LocalPerception
from breathvl.registration.refine_prior import RefinePrior
from breathvl.registration.stage import Registered, ScoredHypotheses
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.belief import BeliefSettings
from breathvl.tracking.methods import get_method
from breathvl.tracking.navigator import (
    Hypothesis,
    Navigator,
    NavigatorSettings,
    NavigatorStep,
)
from breathvl.tracking.navigator_method import NavigatorStrategy
from breathvl.tracking.orientation_anchor import AnchorSettings
from breathvl.tracking.quality import TrackingState
from breathvl.tracking.schedule import ReplaySchedule
from breathvl.tracking.start import StartHint
from breathvl.tracking.tracker import Tracker, initial_pose, local_tracker

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)
DEPTH = np.ones((64, 64), dtype=np.float32)  # the fake registrar does not look at it
MM_COST = 0.2  # the fake registrar's cost per mm from its target

CLASSIC = {"roll_belief": False, "spread_mass": 0.0}
"""Parts 1, 2 and 5 on their own: no roll belief (its candidates and its say in the
state) and the spread of the hypotheses only (these tests pass no frame motion)."""


def _look(position: Sequence[float] | NDArray[np.float64],
          forward: Sequence[float] | NDArray[np.float64] = (0.0, 0.0, -1.0)) -> Pose:
    return Pose.look_at(np.asarray(position, dtype=np.float64),
                        np.asarray(forward, dtype=np.float64), np.array([0.0, -1.0, 0.0]))


A = _look((0.0, 0.0, 20.0))  # mid-trachea, looking down it
RMB_DIR = np.array([15.0, 0.0, -20.0]) / 25.0
T = _look(0.8 * np.array([15.0, 0.0, -20.0]), RMB_DIR)  # 20 mm down the RMB


class _DistanceRegistrar:
    """Cost = ``mm_cost`` (MM_COST) · distance (mm) from ``target``. The refinement
    returns the target itself (cost 0), or with ``to_target=False`` the start
    unchanged. Records every call's poses, prior and costs."""

    reach = 20.0
    mm_cost = MM_COST

    def __init__(self, target: Pose, to_target: bool = True) -> None:
        self.target = target
        self.to_target = to_target
        self.calls: list[tuple[list[Pose], NDArray[np.float64], NDArray[np.float64]]] = []
        self.refine_priors: list[RefinePrior | None] = []

    def register(self, depth: NDArray[np.floating], response: DepthResponse,
                 landmarks: Sequence[LandmarkDetection], start: Pose,
                 reorient: bool) -> Registered:
        raise AssertionError("the navigator costs hypotheses, it never calls register")

    def register_hypotheses(self, depth: NDArray[np.floating], response: DepthResponse,
                            landmarks: Sequence[LandmarkDetection], poses: Sequence[Pose],
                            prior_cost: NDArray[np.floating] | None, refine: int,
                            max_evaluations: int, refine_prior: RefinePrior | None = None
                            ) -> ScoredHypotheses:
        costs = np.array([self.mm_cost * np.linalg.norm(p.position - self.target.position)
                          for p in poses])
        prior = np.zeros(len(poses)) if prior_cost is None else np.asarray(prior_cost,
                                                                            dtype=np.float64)
        order = [int(i) for i in np.argsort(costs + prior, kind="stable")[:refine]]
        if self.to_target:
            refined = tuple(Registered(self.target, 0.0, float(costs[i]), 5, ()) for i in order)
        else:
            refined = tuple(Registered(poses[i], float(costs[i]), float(costs[i]), 1, ())
                            for i in order)
        self.calls.append((list(poses), prior.copy(), costs))
        self.refine_priors.append(refine_prior)
        return ScoredHypotheses(costs, tuple(order), refined)


def _step(nav: Navigator, reg: _DistanceRegistrar,
          proposal: SemanticProposal | None = None) -> NavigatorStep:
    return nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), proposal)


def _same(a: Pose, b: Pose) -> bool:
    return bool(np.allclose(a.position, b.position, atol=1e-9)
                and np.allclose(a.rotation, b.rotation, atol=1e-9))


def test_a_known_start_concentrates_the_belief(small_map: AirwayMap) -> None:
    known = Navigator(small_map, K, A, known_start=True)
    assert known.belief.mass_near(A.position, 6.0) > 0.8
    assert not known.lost
    unknown = Navigator(small_map, K, A)
    # spread over the whole trachea (21 places, 2 mm apart): 7 of them within 6 mm
    assert unknown.belief.mass_near(A.position, 6.0) == pytest.approx(7 / 21)
    assert unknown.lost


def test_the_reported_pose_is_the_candidate_of_lowest_cost_plus_belief_cost(
        small_map: AirwayMap) -> None:
    # candidates at the belief's 6 strongest places besides the hypotheses, so that
    # their belief costs differ; the belief hears no registration, so it only
    # diffuses around A and its cost can be worked by hand
    s = NavigatorSettings(**CLASSIC, belief_places=6, belief_from_registration=False)
    nav = Navigator(small_map, K, A, s, known_start=True)
    rolled = Pose(A.rotation @ Rotation.from_rotvec([0.0, 0.0, 0.6]).as_matrix(), A.position)
    nav.hypotheses.append(Hypothesis(rolled, np.zeros(3), 0.0, np.inf))
    reg = _DistanceRegistrar(_look((0.0, 0.0, 15.0)), to_target=False)
    last = A
    for frame in range(1, 4):
        step = _step(nav, reg)
        poses, prior, costs = reg.calls[-1]
        best = int(np.argmin(costs + prior))
        assert _same(step.pose, poses[best])
        assert step.cost == pytest.approx(costs[best])
        # docs/navigator.md, part 2: the extra cost is 0.02 · -log belief (from the
        # best-supported candidate's) + 0.005 per rad² of rotation from the last pose.
        # The belief started as a Gaussian of 4 mm around A and spread by 2.5 mm per
        # frame along the straight trachea, and it is read through a kernel of one
        # place spacing (2 mm): -log belief = d² / (2 σ²) + const, d the distance from
        # A, σ² = 4² + frames · 2.5² + 2²
        sigma2 = 4.0 ** 2 + frame * 2.5 ** 2 + 2.0 ** 2
        d2 = np.array([np.sum((p.position - A.position) ** 2) for p in poses])
        angle = np.array([rotation_angle(last.rotation, p.rotation) for p in poses])
        expected = 0.02 * (d2 - d2.min()) / (2 * sigma2) + 0.005 * angle ** 2
        np.testing.assert_allclose(prior, expected, rtol=1e-2, atol=1e-6)
        assert d2.max() >= 12.0 ** 2  # the belief's places reach 12 mm from A
        if frame == 1:  # the rolled hypothesis pays its roll: 0.005 · 0.6²
            i = next(i for i, p in enumerate(poses) if _same(p, rolled))
            assert prior[i] == pytest.approx(0.005 * 0.6 ** 2, rel=1e-6)
        last = step.pose


def test_the_belief_cost_can_outweigh_a_lower_registration_cost(
        small_map: AirwayMap) -> None:
    # two hypotheses, A where the belief is and B 10 mm up the trachea, cheaper by 0.4:
    # no belief places or velocity, so they are the only candidates
    b_pose = _look((0.0, 0.0, 30.0))
    target = _look((0.0, 0.0, 26.0))  # A costs 6 mm · 0.2 = 1.2, B 4 mm · 0.2 = 0.8
    runs = {}
    for use_belief in (True, False):
        s = NavigatorSettings(**CLASSIC, use_belief=use_belief, belief_places=0, belief_weight=1.0,
                              velocity_gain=0.0, lumen_roll=False)
        nav = Navigator(small_map, K, A, s, known_start=True)
        nav.hypotheses = [Hypothesis(A, np.zeros(3), 0.5, np.inf),
                          Hypothesis(b_pose, np.zeros(3), 0.5, np.inf)]
        before = nav.belief.probability.copy()
        reg = _DistanceRegistrar(target, to_target=False)
        runs[use_belief] = (_step(nav, reg), reg)
        if not use_belief:
            # no belief cost: the prior is the rotation term alone, 0 for the same rotation
            np.testing.assert_array_equal(reg.calls[0][1], np.zeros(2))
            np.testing.assert_array_equal(nav.belief.probability, before)  # never touched
    with_belief, reg = runs[True]
    poses, prior, costs = reg.calls[0]
    assert [_same(p, q) for p, q in zip(poses, [A, b_pose], strict=True)] == [True, True]
    np.testing.assert_allclose(costs, [1.2, 0.8])
    assert prior[0] == 0.0 and prior[1] > 0.4  # B is 10 mm (about 2 sigma) off the belief
    assert _same(with_belief.pose, A)
    assert _same(runs[False][0].pose, b_pose)


def test_a_lost_track_is_declared_and_found_again(small_map: AirwayMap) -> None:
    # the registration alone re-weights the belief when it is off: the belief hears
    # only the semantic loop, so the contradiction lasts while the costs say T
    # (and, without proposals here, nothing would bring a belief spread over the
    # tree back: relocalize_spread 0 keeps it where it was)
    s = NavigatorSettings(**CLASSIC, belief_from_registration=False, relocalize_spread=0.0)
    nav = Navigator(small_map, K, A, s, known_start=True)
    reg = _DistanceRegistrar(A)
    states = [_step(nav, reg).quality.state for _ in range(3)]
    assert TrackingState.LOST not in states
    reg.target = T  # the cost now says 20 mm down the RMB, the belief says mid-trachea
    lost = [_step(nav, reg) for _ in range(4)]
    assert all(_same(st.pose, T) for st in lost)
    assert all(st.quality.state == TrackingState.LOST for st in lost)
    assert all(st.quality.confidence < s.lost_below for st in lost)
    reg.target = A  # evidence and belief agree again: found within a few frames (while
    # lost, part of the belief is spread over the tree every frame, to relocalize)
    again = [_step(nav, reg).quality for _ in range(6)]
    first = next(i for i, q in enumerate(again) if q.state != TrackingState.LOST)
    assert again[first].confidence >= s.found_above
    assert all(q.state != TrackingState.LOST for q in again[first:])


def test_registration_evidence_moves_the_belief_to_where_the_cost_is_low(
        small_map: AirwayMap) -> None:
    # belief_from_registration on; the belief's places costed every frame
    nav = Navigator(small_map, K, A, NavigatorSettings(**CLASSIC, belief_places=12), known_start=True)
    reg = _DistanceRegistrar(A)
    _step(nav, reg)
    reg.target = T
    jump = _step(nav, reg)
    assert jump.quality.state == TrackingState.LOST  # the belief was elsewhere
    after = [_step(nav, reg).quality for _ in range(2)]
    assert all(q.state != TrackingState.LOST for q in after)
    assert nav.branch() == "RMB"


def _confidence_around(nav: Navigator, near_mass: float) -> None:
    """Put ``near_mass`` of the belief on A's place, the rest at LMB's far end."""
    b = nav.belief
    p = np.zeros(b.size)
    p[int(np.argmin(np.linalg.norm(b.positions - A.position, axis=1)))] = near_mass
    p[int(np.argmin(np.linalg.norm(b.positions - [-15.0, 0.0, -20.0], axis=1)))] = \
        1.0 - near_mass
    b.probability = p


def test_the_confidence_is_support_times_fit_and_the_state_follows_it(
        small_map: AirwayMap) -> None:
    # docs/navigator.md, part 5: support = the belief's mass within 6 mm of the pose;
    # fit = 1 up to a cost of 0.01, exp(-(cost - 0.01) / 0.02) above; confidence =
    # support × fit; `uncertain` below 0.5 or with hypotheses more than 5 mm apart
    # (weighted RMS from the reported pose), `tracking` otherwise
    offsets = np.arange(-20.0, 21.0, 2.0)  # the trachea's places, 2 mm apart, from A
    moved = np.exp(-0.5 * (offsets / 2.5) ** 2)  # one frame of motion, 2.5 mm
    kept = moved[np.abs(offsets) <= 6.0].sum() / moved.sum()  # 0.996
    support = 0.7 * kept  # 0.7 of the belief on A's place, the rest 43 mm away

    def quality(cost: float, far_weight: float = 0.0) -> tuple[float, float, TrackingState]:
        nav = Navigator(small_map, K, A, NavigatorSettings(**CLASSIC), known_start=True)
        far = _look((0.0, 0.0, 10.0))  # 10 mm from A
        nav.hypotheses = [Hypothesis(A, np.zeros(3), 1.0 - far_weight, cost),
                          Hypothesis(far, np.zeros(3), far_weight, cost)]
        _confidence_around(nav, 0.7)
        q = nav.hold()  # the belief moves one frame, the pose is held
        return q.confidence, q.position_spread_mm, q.state

    for cost, fit in ((0.0, 1.0), (0.01, 1.0), (0.02, np.exp(-0.5)), (0.03, np.exp(-1.0)),
                      (0.05, np.exp(-2.0))):
        confidence, spread, state = quality(cost)
        assert confidence == pytest.approx(support * fit, abs=1e-3), cost
        assert spread == 0.0
        # 0.697, 0.697, 0.423, 0.256, 0.094: tracking above 0.5; the support (0.697)
        # is above the lost threshold, so a poor fit alone is never lost
        assert state == (TrackingState.TRACKING if fit == 1.0 else TrackingState.UNCERTAIN)
    # a second hypothesis 10 mm away with weight w: spread sqrt(w) · 10 mm
    confidence, spread, state = quality(0.0, far_weight=0.2)
    assert spread == pytest.approx(np.sqrt(0.2) * 10.0)  # 4.47 mm
    assert confidence == pytest.approx(support, abs=1e-3) and state == TrackingState.TRACKING
    _, spread, state = quality(0.0, far_weight=0.3)
    assert spread == pytest.approx(np.sqrt(0.3) * 10.0)  # 5.48 mm
    assert state == TrackingState.UNCERTAIN


def test_lost_and_found_have_hysteresis(small_map: AirwayMap) -> None:
    s = NavigatorSettings(**CLASSIC)
    assert s.lost_below < 0.25 < s.found_above
    nav = Navigator(small_map, K, A, s, known_start=True)  # the held pose is A
    # a confidence between the two thresholds keeps the state it had
    _confidence_around(nav, 0.25)
    q = nav.hold()
    assert s.lost_below < q.confidence < s.found_above
    assert q.state == TrackingState.UNCERTAIN and not nav.lost
    nav.lost = True
    _confidence_around(nav, 0.25)
    assert nav.hold().state == TrackingState.LOST
    # above found_above it is found again, below lost_below it is lost
    _confidence_around(nav, 0.6)
    assert nav.hold().state != TrackingState.LOST and not nav.lost
    _confidence_around(nav, 0.05)
    assert nav.hold().state == TrackingState.LOST and nav.lost


def test_a_lost_navigator_re_injects_rolled_poses_at_the_belief_modes(
        small_map: AirwayMap) -> None:
    s = NavigatorSettings(**CLASSIC, belief_places=0)
    nav = Navigator(small_map, K, A, s)  # unknown start: lost
    reg = _DistanceRegistrar(A, to_target=False)
    _step(nav, reg)
    poses = reg.calls[0][0]
    assert len(poses) == 1 + s.inject_modes * s.inject_rolls
    injected = poses[1:1 + s.inject_rolls]
    assert all(np.allclose(p.position, injected[0].position) for p in injected)
    assert len({round(float(np.arctan2(p.rotation[1, 0], p.rotation[0, 0])), 6)
                for p in injected}) == s.inject_rolls
    # each injected place is at least inject_separation_mm from the hypothesis
    for p in poses[1:]:
        assert np.linalg.norm(p.position - A.position) >= s.inject_separation_mm


class _SecondRefinesBetter(_DistanceRegistrar):
    """The first refined start stays where it is, the second reaches the target (cost 0)."""

    def register_hypotheses(self, depth: NDArray[np.floating], response: DepthResponse,
                            landmarks: Sequence[LandmarkDetection], poses: Sequence[Pose],
                            prior_cost: NDArray[np.floating] | None, refine: int,
                            max_evaluations: int, refine_prior: RefinePrior | None = None
                            ) -> ScoredHypotheses:
        scored = super().register_hypotheses(depth, response, landmarks, poses, prior_cost,
                                             refine, max_evaluations, refine_prior)
        first, second = scored.refined_index
        cost = float(scored.costs[first])
        refined = (Registered(poses[first], cost, cost, 1, ()),
                   Registered(self.target, 0.0, float(scored.costs[second]), 1, ()))
        return ScoredHypotheses(scored.costs, scored.refined_index, refined)


def test_a_single_hypothesis_keeps_the_best_refinement(small_map: AirwayMap) -> None:
    target = _look((0.0, 0.0, 17.0))
    # a floor of 1e-3 keeps every place's belief cost on this small tree below the
    # first refinement's cost (the shipped 1e-4 puts the farthest places above it)
    s = NavigatorSettings(**CLASSIC, hypotheses=1, refine=2, rotation_weight=0.0, belief_places=12,
                          belief=BeliefSettings(relocalize=1e-3))
    nav = Navigator(small_map, K, A, s, known_start=True)
    reg = _SecondRefinesBetter(target, to_target=False)
    step = _step(nav, reg)
    _, prior, _ = reg.calls[0]
    # the second refinement reached the target at cost 0; every candidate's belief
    # cost is below 0.2, the first refinement's cost (it starts 1 mm or more off the
    # target): the target has the lowest cost + belief cost of the frame
    assert prior.max() < 0.2
    assert _same(step.pose, target)


def test_no_refinement_reports_the_best_costed_candidate(small_map: AirwayMap) -> None:
    nav = Navigator(small_map, K, A, NavigatorSettings(**CLASSIC, refine=0), known_start=True)
    reg = _DistanceRegistrar(_look((0.0, 0.0, 15.0)), to_target=False)
    step = _step(nav, reg)
    poses, prior, costs = reg.calls[0]
    assert _same(step.pose, poses[int(np.argmin(costs + prior))])


# -- end to end: local_tracker, the real registrar, shaded frames ----------------------
def _shaded(amap: AirwayMap, pose: Pose) -> NDArray[np.uint8]:
    """A frame lit from the camera: radiance cos(incidence) / d², the optics'
    vignetting, 97th percentile at 80 %, display gamma 2.2 (what the shading
    estimator inverts). One ray cast; no OpenGL."""
    rays = K.pixel_rays()
    dirs = rays @ pose.rotation.T
    dist, face = amap.raycaster.cast(np.broadcast_to(pose.position, dirs.shape), dirs)
    normals = np.asarray(amap.mesh.face_normals)[np.maximum(face, 0)]
    cos = np.clip(np.abs((normals * dirs).sum(axis=1)), 0.05, 1.0)
    rad = np.where(np.isfinite(dist), cos / np.maximum(dist, 1.0) ** 2, 0.0)
    rad = rad.reshape(K.height, K.width) * K.vignetting(0.7)
    x = np.clip(0.8 * rad / np.percentile(rad, 97), 0.0, 1.0) ** (1 / 2.2)
    return (np.stack([x, 0.45 * x, 0.4 * x], axis=-1) * 255 + 0.5).astype(np.uint8)


class _FixedBackend:
    """Always answers the trachea at 30 % of its length."""

    name = "fixed"

    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        return SemanticProposal(branch="Trachea", insertion_depth=0.3, landmarks=(),
                                description="", confidence=0.8, frame=frame_index,
                                latency_ms=1.0, backend=self.name)


def test_the_navigator_needs_a_schedule(small_map: AirwayMap) -> None:
    with pytest.raises(ValueError, match="needs a semantic schedule"):
        local_tracker(small_map, K, get_method("navigator"), ShadingDepthEstimator(K))


def test_local_tracker_navigates_shaded_frames_inside_the_airway(
        small_map: AirwayMap) -> None:
    schedule = ReplaySchedule(_FixedBackend(), every=2, delay=1)
    tracker = local_tracker(small_map, K, get_method("navigator"), ShadingDepthEstimator(K),
                            schedule=schedule)
    assert isinstance(tracker.strategy, NavigatorStrategy)
    assert tracker.strategy.navigator.lost  # no start hint
    start = initial_pose(small_map.tree)
    np.testing.assert_allclose(start.position, [0.0, 0.0, 38.0], atol=1e-9)
    updates, truths = [], []
    for i in range(12):  # 1.5 mm per frame down the trachea, z from 38 to 21.5
        truths.append(Pose(start.rotation, start.position + np.array([0.0, 0.0, -1.5 * i])))
        updates.append(tracker.process(_shaded(small_map, truths[-1]), i, i / 15))
    tracker.close()
    for u in updates:
        assert u.quality is not None
        assert str(u.status) == "ok" and u.cost is not None
        assert small_map.contains(u.pose.position[None, :])[0]
        assert u.branch == "Trachea"
    # requested on frames 0, 2, 4, ..., arriving one frame later
    assert [u.proposal is not None for u in updates] == [False, True] * 6
    assert [u.semantic_valid for u in updates] == [False, True] * 6
    # the poses follow the frames down the trachea, not the backend's fixed answer
    # (30 % of the trachea's 40 mm: z = 28): holding that answer would be 4.5 mm off
    # (median over the frames) and 6.5 mm on the last frame, holding the start 8.25
    # and 16.5 mm. Measured: median 1.5 mm, at most 5.5 mm (frame 1, where the first
    # proposal's depth is injected), 1.5 mm on the last frame.
    err = np.array([np.linalg.norm(u.pose.position - t.position)
                    for u, t in zip(updates, truths, strict=True)])
    assert np.median(err) < 3.0, err
    assert err.max() < 7.0, err
    assert err[-1] < 3.0, err
    assert updates[-1].pose.position[2] < 28.0 - 3.0  # past the backend's answer
    # a straight tube: the walls put the pose on the axis, where the truth is
    lateral = [np.linalg.norm(u.pose.position[:2]) for u in updates]
    assert max(lateral) < 0.5, lateral


class _FlatDepth:
    name = "flat"
    response = Z_DEPTH_RESPONSE
    undistorts = True

    def estimate(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        return np.ones(frame.shape[:2], dtype=np.float32)


def test_a_frame_without_structure_holds_the_pose_with_a_quality(
        small_map: AirwayMap) -> None:
    tracker = Tracker(small_map, K, get_method("navigator"), LocalPerception(_FlatDepth()),
                      registrar=_DistanceRegistrar(A),
                      schedule=ReplaySchedule(_FixedBackend(), every=1, delay=0),
                      start=StartHint(branch="Trachea", insertion_depth=0.5))
    assert isinstance(tracker.strategy, NavigatorStrategy)
    assert not tracker.strategy.navigator.lost  # a known start
    before = tracker.state.pose
    np.testing.assert_allclose(before.position, [0.0, 0.0, 20.0], atol=1e-9)
    u = tracker.process(np.full((64, 64, 3), 128, dtype=np.uint8), 0, 0.0)
    assert str(u.status) == "held:no-structure"
    assert u.pose is before and u.cost is None
    assert u.quality is not None and u.quality.state != TrackingState.LOST


def test_an_anchor_carried_through_untrusted_frames_prices_turning_away(
        small_map: AirwayMap) -> None:
    anchor = AnchorSettings(weight=0.05, fade_frames=30.0)
    on = Navigator(small_map, K, A, NavigatorSettings(**CLASSIC, anchor=anchor),
                   known_start=True)
    off = Navigator(small_map, K, A, NavigatorSettings(**CLASSIC), known_start=True)
    flipped = Pose(A.rotation @ Rotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix(), A.position)
    for nav in (on, off):
        nav.hypotheses.append(Hypothesis(flipped, np.zeros(3), 0.0, np.inf))
    # A was a tracking frame's rotation; one untrusted frame without a measured
    # rotation since
    on.anchor.advance(True, A.rotation, None)
    on.anchor.advance(False, flipped.rotation, None)
    regs = [_DistanceRegistrar(A), _DistanceRegistrar(A)]
    _step(on, regs[0])
    _step(off, regs[1])
    poses, prior_on, _ = regs[0].calls[0]
    _, prior_off, _ = regs[1].calls[0]
    weight = 0.05 / (1 + 1 / 30)
    expected = np.array([weight * rotation_angle(A.rotation, p.rotation) ** 2 for p in poses])
    np.testing.assert_allclose(prior_on - prior_off, expected, atol=1e-12)
    assert any(_same(p, flipped) for p in poses)
    assert max(prior_on - prior_off) == pytest.approx(weight * np.pi ** 2)
    # the anchor is part of the checkpoint
    again = Navigator(small_map, K, A, NavigatorSettings(**CLASSIC, anchor=anchor))
    again.restore(on.state())
    assert again.anchor.state() == on.anchor.state()


@dataclass(frozen=True)
class _Motion:
    """A frame motion (the navigator's MotionEstimate)."""

    rotation: NDArray[np.float64]
    quality: float
    translation_mm: NDArray[np.float64] | None


def test_the_refinement_is_given_the_rotation_priors_and_the_predicted_position(
        small_map: AirwayMap) -> None:
    turn = Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix()
    motion = _Motion(turn, 0.8, np.array([0.0, 0.0, 2.0]))
    s = NavigatorSettings(**CLASSIC, refine_prior=True, refine_position_weight=2e-4)
    nav = Navigator(small_map, K, A, s, known_start=True)
    reg = _DistanceRegistrar(A)
    nav.step(reg, DEPTH, Z_DEPTH_RESPONSE, (), None, (), motion)
    [prior] = reg.refine_priors
    assert prior is not None
    assert [r.weight for r in prior.rotations] == [s.rotation_weight,
                                                   0.8 * s.motion_rotation_weight]
    np.testing.assert_array_equal(prior.rotations[0].rotation, A.rotation)
    np.testing.assert_allclose(prior.rotations[1].rotation, A.rotation @ turn, atol=1e-12)
    assert prior.position is not None
    np.testing.assert_allclose(prior.position, A.position + A.rotation @ [0.0, 0.0, 2.0])
    assert prior.position_weight == 2e-4
    # without a frame motion there is no predicted position; switched off, no prior
    _step(nav, reg)
    last = reg.refine_priors[-1]
    assert last is not None and last.position is None and last.position_weight == 0.0
    _step(Navigator(small_map, K, A, NavigatorSettings(**CLASSIC), known_start=True), reg)
    assert reg.refine_priors[-1] is None
