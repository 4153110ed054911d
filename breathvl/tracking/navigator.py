"""The tracker we ship (method ``navigator``): several pose hypotheses kept inside
the lumen, weighted by the registration cost and by a belief over places that lives
through time.

Per frame:

1. the place belief (:class:`~breathvl.tracking.belief.PlaceBelief`) is advanced by
   one frame of motion; a semantic proposal re-weights it (never the pose itself);
2. candidates: every hypothesis where it was and where its velocity takes it; on a
   frame with a proposal, or while lost, hypotheses *re-injected* at the belief's
   strongest places that no hypothesis covers (on the centerline, looking along
   it, at several rolls);
3. every candidate is costed in one call (:meth:`Registrar.register_hypotheses`),
   with the belief as an extra cost (``-belief_weight · log belief``); the best
   ``refine`` are refined by the lockstep compass search; up to ``challengers``
   candidates that explain the frame better on their cost alone, away from those,
   are refined in a second call;
4. the refined poses become the new hypotheses (the challengers while their
   refined cost stays below the reported pose's); the reported pose is the one of
   lowest cost + belief cost (or, with dead reckoning switched on, when even that
   one explains the frame poorly and the frame motion was measured, the frame
   motion's prediction); the belief is re-weighted by their positions;
5. the tracking state and confidence (:mod:`breathvl.tracking.quality`): the belief
   mass around the pose and the hypotheses' spread, with hysteresis on ``lost``.

Each part has an ablation switch in :class:`NavigatorSettings`
(:mod:`breathvl.tracking.navigator_settings`; importable from here too).
"""

from __future__ import annotations

import base64
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.errors import InvalidCheckpoint
from breathvl.geometry import Intrinsics, Pose, rotation_angle
from breathvl.perception.base import DepthResponse, LandmarkDetection
from breathvl.perception.lumens import Lumen
from breathvl.registration.refine_prior import RefinePrior
from breathvl.registration.stage import Registrar, ScoredHypotheses
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.belief import PlaceBelief
from breathvl.tracking.lumen_roll import roll_from_lumens
from breathvl.tracking.motion_estimate import MotionEstimate
from breathvl.tracking.navigator_settings import NavigatorSettings
from breathvl.tracking.orientation_anchor import OrientationAnchor
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl.tracking.roll_belief import RollBelief

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Hypothesis:
    """One pose hypothesis: camera-to-CT pose (mm), velocity (mm per frame, CT
    frame), weight, and the weighted FAM cost of its last registration."""

    pose: Pose
    velocity: FloatArray
    weight: float
    cost: float


@dataclass(frozen=True)
class NavigatorStep:
    """What one frame of the navigator gave: the reported pose and its cost, the
    quality, and the number of poses costed."""

    pose: Pose
    cost: float
    quality: TrackingQuality
    evaluations: int


class Navigator:
    """The multi-hypothesis state of one session.

    Args:
        amap, intrinsics: the patient's map and the scope's camera.
        start: the first hypothesis (the session's start pose).
        settings: see :class:`NavigatorSettings`.
        known_start: the start is known (a navigation UI passed it): the belief
            starts concentrated there instead of spread over the root branch.
    """

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics, start: Pose,
                 settings: NavigatorSettings | None = None, known_start: bool = False) -> None:
        self.amap = amap
        self.intrinsics = intrinsics
        self.tree = tree = amap.tree
        self.settings = s = settings or NavigatorSettings()
        self.belief = PlaceBelief(tree, s.belief)
        if known_start:
            self.belief.concentrate(start.position)
        self.hypotheses: list[Hypothesis] = [Hypothesis(start, np.zeros(3), 1.0, np.inf)]
        self.lost = not known_start
        self.frames = 0
        self._rolled: Pose | None = None
        self.roll = RollBelief(s.roll)
        self.anchor = OrientationAnchor(s.anchor)

    # -- candidates ----------------------------------------------------------------
    def _injected(self, places: Sequence[int], up: FloatArray, rolls: int) -> list[Pose]:
        """Poses at belief places: on the centerline, looking distally, image-up as
        close to ``up`` as the view allows, at ``rolls`` rolls (the first: no roll)."""
        b = self.belief
        out = []
        angles = np.arange(rolls) * (2 * np.pi / max(1, rolls))
        for i in places:
            name = self.tree.names[int(b.branch_index[i])]
            fwd = self.tree.tangent_at_depth(name, float(b.depth[i]))
            base = Pose.look_at(b.positions[i], fwd, up)
            for a in angles:
                out.append(Pose(base.rotation @ Rotation.from_rotvec([0, 0, a]).as_matrix(),
                                base.position))
        return out

    def _proposal_places(self, proposal: SemanticProposal, count: int) -> list[int]:
        """The places a proposal alone points at: its ``count`` most likely branches
        (its answer first), each at its insertion depth."""
        b = self.belief
        ranked: list[str] = [proposal.branch] if proposal.branch is not None and \
            proposal.branch in self.tree else []
        post = proposal.branch_posterior or {}
        ranked += [n for n, _ in sorted(post.items(), key=lambda kv: -kv[1])
                   if n in self.tree and n not in ranked]
        depths = proposal.insertion_depths()
        out = []
        for name in ranked[:count]:
            on = np.flatnonzero(b.branch_index == self.tree.index(name))
            out.append(int(on[np.argmin(np.abs(b.depth[on] - depths.get(name, 0.5)))]))
        return out

    def _inject_places(self, proposal: SemanticProposal | None) -> list[int]:
        s = self.settings
        b = self.belief
        if s.use_belief and self.lost and proposal is not None and proposal.branch is not None:
            # lost: relocalize over the whole tree from the proposal itself
            places = self._proposal_places(proposal, s.relocalize_branches)
            places += b.modes(s.inject_modes, s.inject_separation_mm)
            return places
        if s.use_belief:
            places = b.modes(s.inject_modes + len(self.hypotheses), s.inject_separation_mm)
        elif proposal is not None and proposal.branch is not None and proposal.branch in self.tree:
            bi = self.tree.index(proposal.branch)
            on = np.flatnonzero(b.branch_index == bi)
            places = [int(on[np.argmin(np.abs(b.depth[on] - proposal.insertion_depth))])]
        else:
            return []
        held = np.stack([h.pose.position for h in self.hypotheses])
        free = [i for i in places
                if np.min(np.linalg.norm(held - b.positions[i][None], axis=1))
                >= s.inject_separation_mm]
        return free[: s.inject_modes]

    # -- the step ------------------------------------------------------------------
    def usable_motion(self, motion: MotionEstimate | None) -> MotionEstimate | None:
        """``motion`` when part 6 is on and its quality is high enough, else None."""
        s = self.settings
        if not s.frame_motion or motion is None or motion.quality < s.motion_min_quality:
            return None
        return motion

    def predict_belief(self, motion: MotionEstimate | None) -> None:
        """One frame of motion for the belief: moved by the frame motion's advance
        when there is one, else diffused."""
        if motion is not None and motion.translation_mm is not None:
            # the advance: the translation along the previous camera's optical axis
            self.belief.predict_advance(float(motion.translation_mm[2]),
                                        self.settings.motion_sigma_mm)
        else:
            self.belief.predict(1)

    @staticmethod
    def predicted(pose: Pose, velocity: FloatArray, motion: MotionEstimate) -> Pose:
        """``pose`` moved by one frame's ``motion`` (camera frame of ``pose``): its
        rotation, and its advance along the view (the velocity without one)."""
        rotation = pose.rotation @ motion.rotation
        if motion.translation_mm is None:
            return Pose(rotation, pose.position + velocity)
        return Pose(rotation, pose.position + pose.rotation @ motion.translation_mm)

    def begin_frame(self, index: int) -> None:
        """Frame ``index`` starts: the belief records it for late proposals."""
        if self.settings.use_belief:
            self.belief.begin_frame(index)

    def step(self, registrar: Registrar, depth: NDArray[np.floating], response: DepthResponse,
             landmarks: Sequence[LandmarkDetection], proposal: SemanticProposal | None,
             lumens: Sequence[Lumen] = (), motion: MotionEstimate | None = None) -> NavigatorStep:
        """Track one frame whose depth estimate has structure; ``lumens``: the
        frame's tracked lumens, for the roll from the lumens (part 3); ``motion``:
        the camera's motion since the previous frame read from the images (part 6)."""
        s = self.settings
        b = self.belief
        self.frames += 1
        motion = self.usable_motion(motion)
        turned = None if motion is None else motion.rotation
        anchored = self.anchor.ahead(turned)
        if s.use_belief:
            self.predict_belief(motion)
            if self.lost:
                b.flatten(s.relocalize_spread)
            if proposal is not None:
                b.observe_proposal(proposal)
        cands: list[Pose] = []
        owner: list[int] = []
        for k, h in enumerate(self.hypotheses):
            cands.append(h.pose)
            owner.append(k)
            if motion is not None:
                cands.append(self.predicted(h.pose, h.velocity, motion))
                owner.append(k)
            elif np.any(h.velocity):
                cands.append(Pose(h.pose.rotation, h.pose.position + h.velocity))
                owner.append(k)
        if self._rolled is not None:
            cands.append(self._rolled)
            owner.append(0)
            self._rolled = None
        # the roll evidence: the predicted pose at every roll of the roll belief
        # (never chosen as such: the pose turns only when the belief has settled)
        rolls_at = len(cands)
        base_index = 1 if motion is not None else 0
        roll_base = cands[base_index]
        if s.roll_belief:
            extra = self.roll.rolled(roll_base)
            cands.extend(extra)
            owner.extend([-2] * len(extra))
        up = -(self.hypotheses[0].pose.rotation if anchored is None else anchored)[:, 1]
        if s.use_belief and s.belief_places > 0:
            # the belief's strongest places, at the reported pose's roll: their cost is
            # the registration's evidence about the places, and they re-inject
            extra = self._injected(b.modes(s.belief_places, s.place_separation_mm), up,
                                   rolls=1)
            cands.extend(extra)
            owner.extend([-1] * len(extra))
        if proposal is not None or self.lost:
            extra = self._injected(self._inject_places(proposal), up,
                                   rolls=s.inject_rolls if self.lost else s.inject_rolls_found)
            cands.extend(extra)
            owner.extend([-1] * len(extra))
        positions = np.stack([c.position for c in cands])
        prior = np.zeros(len(cands))
        if s.use_belief:
            log_p = b.place_log_prior(positions)
            prior = -s.belief_weight * (log_p - log_p.max())

        def turn2(rotation: FloatArray) -> FloatArray:  # rad² from it to every candidate
            return np.array([rotation_angle(rotation, c.rotation) for c in cands]) ** 2
        last = self.hypotheses[0].pose.rotation
        rot_ahead = last if motion is None else last @ motion.rotation
        motion_weight = 0.0 if motion is None else motion.quality * s.motion_rotation_weight
        anchor_w = 0.0 if anchored is None else self.anchor.weight()
        if s.rotation_weight > 0:
            prior = prior + s.rotation_weight * turn2(last)
        if motion_weight > 0:
            prior = prior + motion_weight * turn2(rot_ahead)
        if anchored is not None:
            prior = prior + anchor_w * turn2(anchored)
        selectable = np.array([o != -2 for o in owner])
        prior = np.where(selectable, prior, np.inf)
        refine_prior = None
        if s.refine_prior:  # the rotation priors, and the predicted position
            refine_prior = RefinePrior.of(
                [(last, s.rotation_weight), (rot_ahead, motion_weight), (anchored, anchor_w)],
                None if motion is None else cands[base_index].position,
                s.refine_position_weight)
        scored = registrar.register_hypotheses(depth, response, landmarks, cands, prior,
                                               refine=min(s.refine, len(cands)),
                                               max_evaluations=s.max_evaluations,
                                               refine_prior=refine_prior)
        scored, challenged = self._refine_challengers(registrar, depth, response, landmarks,
                                                      cands, prior, selectable, scored)
        # the new hypotheses: refined first, then the best unrefined ones
        chosen: list[tuple[Pose, float, float, int]] = []
        challengers: list[tuple[Pose, float, float, int]] = []
        for idx, r in zip(scored.refined_index, scored.refined, strict=True):
            (challengers if idx in challenged else chosen).append(
                (r.pose, r.cost, float(prior[idx]), owner[idx]))
        # the challengers' second call costs its poses again before refining them
        evaluations = len(cands) + len(challenged) + sum(r.evaluations for r in scored.refined)
        order = np.argsort(scored.costs + prior, kind="stable")
        for idx in order:
            if len(chosen) >= s.hypotheses:
                break
            if idx in scored.refined_index:
                continue
            p = cands[idx]
            if chosen and min(np.linalg.norm(p.position - c[0].position) for c in chosen) < 1.0:
                continue
            chosen.append((p, float(scored.costs[idx]), float(prior[idx]), owner[int(idx)]))
        chosen.sort(key=lambda c: c[1] + c[2])  # stable: the refined first among equals
        chosen = chosen[: max(1, s.hypotheses)]
        if motion is not None and chosen[0][1] > s.dead_reckon_cost:
            # dead reckoning: the frame motion's prediction of hypothesis 0
            chosen = [(cands[base_index], float(scored.costs[base_index]),
                       float(prior[base_index]), owner[base_index])]
        for c in challengers:  # kept while they explain the frame better
            if c[1] < chosen[0][1] and min(np.linalg.norm(c[0].position - h[0].position)
                                           for h in chosen) >= s.inject_separation_mm:
                chosen.append(c)
        total = np.array([c[1] + c[2] for c in chosen])
        best = 0
        weights = np.exp(-(total - total.min()) / max(s.cost_temperature, 1e-9))
        weights = weights / weights.sum()
        new: list[Hypothesis] = []
        for (pose, cost, _, k), w in zip(chosen, weights, strict=True):
            velocity = np.zeros(3)
            if k >= 0 and s.velocity_gain > 0:
                old = self.hypotheses[k]
                velocity = (1 - s.velocity_gain) * old.velocity + s.velocity_gain * (
                    pose.position - old.pose.position)
            new.append(Hypothesis(pose, velocity, float(w), cost))
        new.insert(0, new.pop(best))
        if s.roll_belief:
            new = self._settle_roll(new, roll_base, scored.costs[base_index],
                                    scored.costs[rolls_at: rolls_at + s.roll.bins - 1])
        self.hypotheses = new
        reported = new[0]
        pts = np.stack([h.pose.position for h in new])
        wts = np.array([h.weight for h in new])
        quality = self._quality(reported.pose, pts, wts, reported.cost)
        self.anchor.advance(quality.state is TrackingState.TRACKING, reported.pose.rotation,
                            turned)
        if s.lumen_roll and lumens:
            self._rolled = roll_from_lumens(self.amap, self.intrinsics, reported.pose, lumens,
                                            s.lumen_roll_residual, s.lumen_roll_min)
        if s.use_belief and s.belief_from_registration:
            costed = [c.position for c, ok in zip(cands, selectable, strict=True) if ok] + \
                [r.pose.position for r in scored.refined]
            costs = np.concatenate([scored.costs[selectable], [r.cost for r in scored.refined]])
            b.observe_costs(np.stack(costed), costs)
        return NavigatorStep(reported.pose, reported.cost, quality, evaluations)

    def _refine_challengers(self, registrar: Registrar, depth: NDArray[np.floating],
                            response: DepthResponse, landmarks: Sequence[LandmarkDetection],
                            cands: list[Pose], prior: FloatArray,
                            selectable: NDArray[np.bool_], scored: ScoredHypotheses
                            ) -> tuple[ScoredHypotheses, set[int]]:
        """Up to ``challengers`` more candidates refined (in a second call, without the
        refinement prior, which is the reported pose's): the selectable ones of
        lowest cost alone that explain the frame better than the best refined
        candidate did before its refinement, at least ``inject_separation_mm`` from
        the refined ones and from each other. Returns ``scored`` with their
        refinements after its own, and their indices (none: ``scored`` itself)."""
        s = self.settings
        costs = scored.costs
        taken = list(scored.refined_index)
        if s.challengers <= 0 or not taken:
            return scored, set()
        picks: list[int] = []
        for i in np.argsort(costs, kind="stable"):
            i = int(i)
            if len(picks) >= s.challengers or costs[i] >= costs[taken[0]]:
                break
            if selectable[i] and i not in taken and all(
                    np.linalg.norm(cands[i].position - cands[j].position)
                    >= s.inject_separation_mm for j in taken + picks):
                picks.append(i)
        if not picks:
            return scored, set()
        out = registrar.register_hypotheses(depth, response, landmarks,
                                            [cands[i] for i in picks], prior[picks],
                                            refine=len(picks), max_evaluations=s.max_evaluations)
        index = scored.refined_index + tuple(picks[k] for k in out.refined_index)
        return (ScoredHypotheses(costs=costs, refined_index=index,
                                 refined=scored.refined + out.refined), set(picks))

    def _settle_roll(self, new: list[Hypothesis], base: Pose, base_cost: float,
                     rolled_costs: FloatArray) -> list[Hypothesis]:
        """Feed the roll belief with the cost of ``base`` and of ``base`` at the
        belief's other rolls; a reported pose that jumped away from ``base`` starts
        the roll over; when the belief has settled on another roll, every
        hypothesis turns by it."""
        if np.linalg.norm(new[0].pose.position - base.position) > \
                self.settings.inject_separation_mm:
            self.roll.forget_all()
            return new
        self.roll.observe(np.concatenate([[base_cost], rolled_costs]))
        angle = self.roll.switch()
        if angle is None:
            return new
        turn = Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()
        return [replace(h, pose=Pose(h.pose.rotation @ turn, h.pose.position)) for h in new]

    def hold(self, motion: MotionEstimate | None = None) -> TrackingQuality:
        """A frame that is not registered (no structure, a stage unavailable): the
        belief diffuses (or moves by the frame motion's advance), the pose is held;
        returns the quality of the held pose."""
        motion = self.usable_motion(motion)
        if self.settings.use_belief:
            self.predict_belief(motion)
        held, pts = self.hypotheses[0], np.stack([h.pose.position for h in self.hypotheses])
        wts = np.array([h.weight for h in self.hypotheses])
        quality = self._quality(held.pose, pts, wts, held.cost)
        self.anchor.advance(quality.state is TrackingState.TRACKING, held.pose.rotation,
                            None if motion is None else motion.rotation)
        return quality

    def fit(self, cost: float) -> float:
        """How well the reported pose explains the frame, in [0, 1]: 1 up to a cost
        of ``fit_cost``, then ``exp(-(cost - fit_cost) / fit_scale)``. On the
        bench's phantoms the median position error is about 1 mm below a cost of
        0.02 and 6-11 mm above it."""
        s = self.settings
        if not np.isfinite(cost):
            return 1.0
        return float(np.exp(-max(0.0, cost - s.fit_cost) / s.fit_scale))

    def _quality(self, pose: Pose, positions: FloatArray, weights: FloatArray,
                 cost: float = float("nan")) -> TrackingQuality:
        s = self.settings
        spread = float(np.sqrt(np.sum(weights * np.sum((positions - pose.position) ** 2, axis=1))
                               / max(float(weights.sum()), 1e-12)))
        if s.use_belief:
            support = self.belief.mass_near(pose.position, s.confident_radius_mm)
        else:
            support = float(weights[0])
        # lost and found follow the belief's support alone (a poor fit for a few
        # frames, e.g. a blurred frame, must not trigger a relocalization); the
        # confidence a UI sees also says how well the pose explains the frame
        if self.lost:
            self.lost = support < s.found_above
        else:
            self.lost = support < s.lost_below
        confidence = support * self.fit(cost)
        roll_unresolved = s.roll_belief and not self.roll.resolved
        # the reported spread: the radius that holds spread_mass of the belief
        # around the pose (a single hypothesis has no spread of its own)
        reported = spread
        if s.use_belief and s.spread_mass > 0:
            reported = max(spread, s.spread_scale * self.belief.radius_holding(
                pose.position, s.spread_mass))
        if self.lost:
            state = TrackingState.LOST
        elif confidence < s.uncertain_below or spread > s.uncertain_spread_mm or \
                roll_unresolved:
            state = TrackingState.UNCERTAIN
        else:
            state = TrackingState.TRACKING
        return TrackingQuality(state, confidence, reported)

    # -- checkpoints ---------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """The session's navigator state, JSON-ready (:meth:`restore` takes it back
        exactly): the belief's probabilities (little-endian float64, base64), the
        hypotheses (pose as a 4×4
        camera-to-CT matrix, mm; velocity mm per frame; weight; cost), lost or not,
        frames stepped and the lumen-roll candidate."""
        return {
            "belief": base64.b64encode(
                self.belief.probability.astype("<f8").tobytes()).decode("ascii"),
            "hypotheses": [{"pose": h.pose.matrix.tolist(), "velocity": h.velocity.tolist(),
                            "weight": h.weight, "cost": h.cost} for h in self.hypotheses],
            "lost": self.lost, "frames": self.frames,
            "rolled": None if self._rolled is None else self._rolled.matrix.tolist(),
            "roll": self.roll.state(), "anchor": self.anchor.state()}

    def restore(self, state: dict[str, Any]) -> None:
        """Take back what :meth:`state` returned. Raises InvalidCheckpoint when it does
        not fit this map (another number of belief places) or is malformed."""
        try:
            raw = base64.b64decode(str(state["belief"]), validate=True)
            if len(raw) % 8:
                raise InvalidCheckpoint("the checkpoint's belief is not float64 data")
            p = np.frombuffer(raw, dtype="<f8").astype(np.float64)
            if p.shape != (self.belief.size,):
                raise InvalidCheckpoint(f"the checkpoint's belief has {p.size} places, this "
                                        f"map's {self.belief.size}: another map")
            if not (np.all(np.isfinite(p)) and np.all(p >= 0) and p.sum() > 0):
                raise InvalidCheckpoint("the checkpoint's belief is not a distribution")
            hyps = [Hypothesis(Pose.from_matrix(np.asarray(h["pose"], dtype=np.float64)),
                               np.asarray(h["velocity"], dtype=np.float64).reshape(3),
                               float(h["weight"]), float(h["cost"]))
                    for h in state["hypotheses"]]
            if not hyps:
                raise InvalidCheckpoint("the checkpoint holds no hypothesis")
            rolled = state["rolled"]
            self._rolled = None if rolled is None else Pose.from_matrix(
                np.asarray(rolled, dtype=np.float64))
            roll = RollBelief(self.settings.roll)
            if state.get("roll") is not None:  # absent: a checkpoint from before it
                roll.restore(state["roll"])
            self.roll = roll
            self.anchor.restore(state.get("anchor"))  # absent: from before it, or none
            self.belief.probability = p
            self.belief.forget_frames()
            self.hypotheses = hyps
            self.lost = bool(state["lost"])
            self.frames = int(state["frames"])
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, InvalidCheckpoint):
                raise
            raise InvalidCheckpoint(f"malformed navigator state: {e!r}") from None

    def branch(self) -> str:
        """The branch the motion context is built from: the belief's (or, without
        one, the reported pose's)."""
        if self.settings.use_belief:
            return self.belief.branch()
        names, _ = self.tree.locate(self.hypotheses[0].pose.position[None, :])
        return names[0]

