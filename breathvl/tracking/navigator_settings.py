"""The ``navigator`` method's parameters and ablation switches
(:class:`NavigatorSettings`; the method itself: :mod:`breathvl.tracking.navigator`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from breathvl.registration.cost import CostWeights
from breathvl.tracking.belief import BeliefSettings
from breathvl.tracking.orientation_anchor import AnchorSettings
from breathvl.tracking.roll_belief import RollSettings


@dataclass(frozen=True)
class NavigatorSettings:
    """Parameters and ablation switches of the ``navigator`` method.

    Attributes:
        use_belief: part 1: the place belief (off: no belief cost, no re-injection
            from it; proposals re-inject at their own branch and depth).
        hypotheses: part 2: hypotheses kept from frame to frame. One by default:
            three (``refine`` 2, ``belief_places`` 12) tracked worse on the five
            900-frame bench cases (8.6 against 6.0 mm): they let a pose jump to a
            look-alike place. Candidates are still re-injected at the belief's modes.
        refine: candidates refined per frame.
        max_evaluations: compass-search budget per refined candidate.
        belief_weight: weight of ``-log belief`` in the candidates' cost.
        inject_modes: belief places re-injected on a proposal frame (or while lost).
        inject_rolls: rolls tried per re-injected place while lost.
        inject_rolls_found: rolls tried per re-injected place while found (with the
            roll belief, 1: a found track's roll changes only as its frames
            and its roll belief say).
        inject_separation_mm: a place within this distance of a hypothesis is not
            re-injected.
        dead_reckon_cost: dead reckoning, off by default (inf): when even the best
            candidate costs more than this after its refinement (the frame is
            explained by no pose tried: on the held-out cases the median error of
            such frames is 9.6 mm, against 1.9 below 0.1) and the frame motion is
            usable, the reported pose is the frame motion's prediction (the last
            pose moved by the measured motion) instead of the refined candidate,
            whose refinement turns the view where the estimate's errors lead. At 0.1
            (the bench's ``navigator/dead-reckoning``) the tuning set tracked 5.12 mm
            against 5.75 and the held-out set 6.33 against 6.88, but its neighbours
            on the tuning set (0.06, 0.15) did not, and on both sets more
            ``tracking`` frames were more than 90° off (docs/navigator.md).
        challengers: candidates kept beside the reported pose (0: none, the
            bench's ``navigator/no-challengers``). Each frame,
            up to this many of the candidates that explain it better (lower cost
            alone) than the reported pose does, away from it (a place re-injected
            from a proposal or while lost, or a challenger of the frame before), are
            refined and kept as hypotheses: costed every frame, their cost feeds the
            belief, and they become the reported pose only when the cost with the
            belief's prior says so. Without them a place that the belief has all but
            ruled out is costed only on the frames that re-inject it, and a lost
            track waits for the semantic loop to move the belief. Chosen on the
            tuning set: 5.37 mm with 2 against 5.70 with 1, 5.49 with 3 and 5.75
            with none; the held-out set confirmed it (5.72 against 6.88 mm;
            docs/navigator.md).
        belief_places: the belief's strongest places costed every frame (at the
            reported roll), at least ``place_separation_mm`` apart: the
            registration's evidence about the belief, and candidates.
        refine_prior, refine_position_weight: the compass search minimizes the cost
            plus the candidates' rotation priors (from the last pose, the frame
            motion's prediction, the orientation anchor) and
            ``refine_position_weight`` per mm² from the frame motion's predicted
            position (:class:`~breathvl.registration.refine_prior.RefinePrior`), so
            that it does not drift along a direction the cost cannot see (roll in a
            round tube, depth along the trachea). Off by default: on the tuning set
            2e-4 per mm² tracked 5.25 mm against 5.66, on the held-out set 7.84
            against 6.58 (docs/navigator.md).
        belief_from_registration: the costs re-weight the belief (off: the belief
            hears only the semantic loop).
        rotation_weight: extra cost per rad² of rotation from the last reported
            pose (the scope's roll is continuous; a round lumen does not show it).
        velocity_gain: smoothing of each hypothesis' velocity (0 = no velocity).
        cost_temperature: hypothesis weight ``exp(-Δcost / cost_temperature)``.
        confident_radius_mm: the confidence is the belief mass within this radius of
            the reported position.
        lost_below, found_above: the belief's support of the reported pose (its
            mass within ``confident_radius_mm``) below which the track is declared
            lost, and above which a lost track is declared found again.
        uncertain_below: a found track with a confidence below this, or a spread
            above ``uncertain_spread_mm``, is ``uncertain``.
        relocalize_branches: while lost, candidates at the proposal's this many
            most likely branches (at their insertion depths), anywhere in the tree.
        relocalize_spread: while lost, this fraction of the belief is spread
            uniformly every frame, so that the proposals can move it anywhere.
        fit_cost, fit_scale: the fit of the reported pose (:meth:`Navigator.fit`),
            a factor of the confidence.
        lumen_roll: part 3: roll and child from the detected lumens
            (:mod:`breathvl.tracking.lumen_roll`): the reported pose rolled as
            they say is a candidate of the next frame, when the fit's mean angular
            residual is below ``lumen_roll_residual`` rad and the roll at least
            ``lumen_roll_min`` rad. Off by default: on bench cases 101 and 105
            (450 frames) it made the rotation error worse (101: 72° against 23°),
            the detected lumens lining up with the wrong children as often as not.
        weights: the registration cost (None = the method's: depth, a weak
            centerline prior and the lumen barrier; ``CostWeights()`` = the
            paper's, the cost ablation).
        render_width: width of the navigator's depth grid, px (16: 16×12 rays per
            pose on a 4:3 camera; the paper's methods use 24): on cases 101 and 102
            as good as 24 (3.1, 8.9 against 3.8, 6.8 mm) at 25 frames/s against 14.
        depth_sampling: how the frame's depth is resampled to that grid (``center``:
            at the renderer's rays; :attr:`RegistrationOptions.depth_sampling`).
        frame_motion: part 6: the motion read from the frames
            (:class:`MotionEstimate`) predicts each hypothesis
            (its rotation, roll included, and its advance along the view), the
            rotation prior is measured from that prediction, and the belief moves by
            the advance instead of diffusing (off: the velocity and the last pose
            predict, the belief diffuses by ``belief.motion_mm`` per frame).
        motion_rotation_weight: with a frame motion of quality q, the extra cost is
            ``q · motion_rotation_weight`` per rad² of rotation from the predicted
            rotation (on top of ``rotation_weight`` from the last one).
        motion_sigma_mm: with a frame motion, the belief's per-frame motion error.
        motion_min_quality: a frame motion below this quality is not used.
        motion_depth_gain: the tube depth that scales the frame motion's advance
            (``SessionFrameMotion``) times this.
        spread_mass, spread_scale: the reported ``position_spread_mm`` is
            ``spread_scale`` times the radius around the reported position that
            holds ``spread_mass`` of the belief (or the hypotheses' spread, when
            larger; 0: the hypotheses' spread alone). 1.3 × the 90 % radius covered
            the error on 84.7 % of the tuning set's frames (1.0: 77.4 %, 1.85 would
            be needed for 90 %: the belief's tails are too thin).
        roll_belief: part 7: the roll is kept as a distribution
            (:mod:`breathvl.tracking.roll_belief`) fed by the cost of the
            predicted pose at every roll; a frame whose roll is unresolved is not
            ``tracking``, and the pose turns to another roll only when the
            distribution has settled there (off: the cheapest candidate's roll).
        roll: the roll belief's settings.
        anchor: part 9: the orientation carried by the frame motion while the track
            is not trusted (:mod:`breathvl.tracking.orientation_anchor`).
        belief: the place belief's settings.
    """

    use_belief: bool = True
    hypotheses: int = 1
    refine: int = 1
    max_evaluations: int = 40
    belief_weight: float = 0.02
    inject_modes: int = 2
    inject_rolls: int = 8
    inject_rolls_found: int = 1
    inject_separation_mm: float = 6.0
    challengers: int = 2
    belief_places: int = 0
    dead_reckon_cost: float = float("inf")
    refine_prior: bool = False
    refine_position_weight: float = 0.0
    place_separation_mm: float = 4.0
    belief_from_registration: bool = True
    rotation_weight: float = 0.005
    velocity_gain: float = 0.5
    cost_temperature: float = 0.02
    confident_radius_mm: float = 6.0
    lost_below: float = 0.15
    found_above: float = 0.35
    uncertain_below: float = 0.5
    uncertain_spread_mm: float = 5.0
    relocalize_branches: int = 3
    relocalize_spread: float = 0.05
    fit_cost: float = 0.01
    fit_scale: float = 0.02
    lumen_roll: bool = False
    lumen_roll_residual: float = 0.2
    lumen_roll_min: float = 0.17
    weights: CostWeights | None = None
    render_width: int = 16
    depth_sampling: str = "center"
    frame_motion: bool = True
    motion_rotation_weight: float = 0.05
    motion_sigma_mm: float = 1.0
    motion_min_quality: float = 0.05
    motion_depth_gain: float = 1.3
    spread_mass: float = 0.9
    spread_scale: float = 1.3
    roll_belief: bool = True
    roll: RollSettings = field(default_factory=RollSettings)
    anchor: AnchorSettings = field(default_factory=AnchorSettings)
    belief: BeliefSettings = field(default_factory=BeliefSettings)
