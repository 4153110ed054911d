"""A belief over where the scope is in the airway tree, filtered through time.

The state space is a set of *places*: points every ``spacing`` mm along every
branch's centerline (both ends included). The belief is a probability over places,
updated per frame by an HMM forward recursion:

- **predict**: the scope moves along the tree, to a place on its own branch, its
  parent or a child, by a distance that is Gaussian with standard deviation
  ``motion_mm`` per frame (the hand's speed bound), plus a small uniform floor
  (``relocalize``: a scope pulled back fast, or a tracker that was wrong);
- **semantic evidence** (:meth:`PlaceBelief.observe_proposal`): the backend's
  whole branch posterior when it gives one (the atlas), else its answer with its
  confidence (the rest of the mass spread over the other branches); on the answered
  branch, the insertion depth sharpens it along the branch;
- **registration evidence** (:meth:`PlaceBelief.observe_costs`): the FAM cost
  at poses costed this frame (the hypotheses, and poses at the belief's strongest
  places), as a likelihood of the places near them; places that were not costed
  are left neutral, so a hypothesis' absence is no evidence against a place.

The motion context given to the semantic backend is read from the belief
(:meth:`PlaceBelief.branch` through a :class:`~breathvl.semantic.context.MotionHistory`),
so one wrong proposal re-weights the belief instead of writing itself into the next
prompt.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from breathvl.airway.tree import CenterlineTree
from breathvl.semantic.proposal import SemanticProposal, answer_distribution

FloatArray = NDArray[np.float64]

SHIFT_REACH_MM = 16.0
"""How far along the tree :meth:`PlaceBelief.predict_advance` can move a place in one
frame, mm (the scope's fastest moves are about 6 mm per frame at 15 fps)."""

_OFFSET = 1000.0


@dataclass(frozen=True)
class BeliefSettings:
    """Parameters of the place belief.

    Attributes:
        spacing: distance between places along a centerline, mm.
        motion_mm: standard deviation of the distance the scope moves per frame, mm.
        relocalize: probability per frame of a jump anywhere (the uniform floor).
            Chosen on the tuning set (``bench/sweep.py``): 1e-4 tracked 6.83 mm
            against 8.05 at 1e-3, and the held-out set confirmed it (6.98 against
            7.93 mm; heavy degradations 7.32 against 11.08). The floor is what lets
            a run of proposals that all say the same wrong branch (a blurred frame
            looks like the trachea to the atlas) pull the pose away from a good
            track, so a lower floor asks for more of them; a lost track is spread
            by the navigator's own ``relocalize_spread``.
        proposal_power: exponent on the backend's branch posterior (< 1 tempers an
            over-confident backend).
        proposal_floor: likelihood given to branches the backend gave (almost) no
            mass, so that no single proposal rules a branch out.
        depth_sigma_mm: how far along the answered branch its insertion depth is
            trusted, mm.
        answer_power: exponent on the likelihood of a proposal without a posterior
            (one answered branch and a confidence: the ``openai`` backend's). Such an
            answer is read as if its errors were spread evenly over every other
            branch, which makes one answer outweigh dozens of frames of registration
            cost; and its context is the tracker's own, so its errors repeat the
            tracker's. < 1 tempers it; 1 takes it as it is.
        position_sigma_mm: spread of a known position (a start), mm.
        cost_radius_mm: a costed pose is evidence for the places this close to it.
        cost_temperature: the registration cost as a likelihood,
            ``exp(-Δcost / cost_temperature)``.
        max_lag_frames, min_lag_frames: a proposal made from a frame between
            ``min_lag_frames`` and ``max_lag_frames`` frames back is evidence about
            that frame (:meth:`PlaceBelief.observe_proposal`): applied where the
            scope was then, and the frames since replayed on top. Any other
            proposal is applied to the current frame; ``max_lag_frames`` 0 (the
            shipped setting): all of them. With proposals once a second and a
            second late, 45 gave 19.9 mm against 28.5 on the held-out set but 19.9
            against 18.9 on the tuning set, so it stays off (docs/navigator.md).
            One or two frames late the scope has moved less than the places'
            spacing; replaying those made 5 of 7 tuning cases worse at the
            navigator's own rate, hence ``min_lag_frames``.
    """

    spacing: float = 2.0
    motion_mm: float = 2.5
    relocalize: float = 1e-4
    proposal_power: float = 1.0
    proposal_floor: float = 0.02
    depth_sigma_mm: float = 6.0
    answer_power: float = 1.0
    position_sigma_mm: float = 4.0
    cost_radius_mm: float = 3.0
    cost_temperature: float = 0.1
    max_lag_frames: int = 0
    min_lag_frames: int = 3


@dataclass
class _FrameRecord:
    """What the belief did during one frame, for a late proposal to be replayed
    under: the belief at the frame's start and the steps applied, in order."""

    index: int
    start: FloatArray
    steps: list[tuple[str, Any]] = field(default_factory=list)


class PlaceBelief:
    """The belief over places of one session.

    Args:
        tree: the patient's centerline tree.
        settings: see :class:`BeliefSettings`.
        start: initial belief: ``None`` = uniform over the root branch (the
            trachea: the scope enters there, depth unknown).
    """

    def __init__(self, tree: CenterlineTree, settings: BeliefSettings | None = None) -> None:
        self.tree = tree
        self.settings = s = settings or BeliefSettings()
        branch, arclength = [], []
        for bi, name in enumerate(tree.names):
            length = tree[name].length
            n = max(2, int(np.ceil(length / s.spacing)) + 1)
            branch.append(np.full(n, bi))
            arclength.append(np.linspace(0.0, length, n))
        self.branch_index: NDArray[np.int64] = np.concatenate(branch).astype(np.int64)
        # the places of branch bi are the contiguous run self._places[bi]
        ends = np.cumsum([len(b) for b in branch])
        self._places = [slice(int(e) - len(b), int(e)) for b, e in zip(branch, ends, strict=True)]
        self.arclength: FloatArray = np.concatenate(arclength)
        lengths = tree.lengths
        self.depth: FloatArray = self.arclength / np.maximum(lengths[self.branch_index], 1e-9)
        self.positions: FloatArray = np.concatenate([
            np.atleast_2d(tree.point_at_depth(name, self.depth[self.branch_index == bi]))
            for bi, name in enumerate(tree.names)])
        self._transition = self._build_transition()
        self._signed = self._build_signed_distances()
        self.probability: FloatArray = np.zeros(len(self.branch_index))
        self._frames: deque[_FrameRecord] = deque(maxlen=max(0, s.max_lag_frames) + 1)
        self.reset()

    @property
    def size(self) -> int:
        """Number of places."""
        return len(self.branch_index)

    def _build_transition(self) -> sparse.csr_matrix:
        """(P, P) row-stochastic motion kernel between places of the same branch or of
        a parent and a child, Gaussian in their distance (without the floor)."""
        s = self.settings
        tree = self.tree
        names = tree.names
        rows, cols, vals = [], [], []
        reach = 4.0 * s.motion_mm + s.spacing
        for bi, name in enumerate(names):
            mine = np.flatnonzero(self.branch_index == bi)
            near = [bi] + [tree.index(c) for c in tree.children(name)]
            parent = tree.parent(name)
            if parent is not None:
                near.append(tree.index(parent))
            other = np.flatnonzero(np.isin(self.branch_index, near))
            d = np.linalg.norm(self.positions[mine][:, None, :]
                               - self.positions[other][None, :, :], axis=2)
            r, c = np.nonzero(d <= reach)
            rows.append(mine[r])
            cols.append(other[c])
            vals.append(np.exp(-0.5 * (d[r, c] / s.motion_mm) ** 2))
        m = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                       np.concatenate(cols))),
                              shape=(self.size, self.size))
        norm = np.asarray(m.sum(axis=1)).ravel()
        return sparse.diags(1.0 / np.maximum(norm, 1e-12)) @ m

    def _build_signed_distances(self) -> sparse.csr_matrix:
        """(P, P) signed distance along the tree (mm, + distal) from place i to place
        j of the same branch, a child or the parent within ``SHIFT_REACH_MM``; the
        pattern of :meth:`predict_advance`'s kernel. Stored as d + offset so that a
        distance of 0 survives the sparse format."""
        tree = self.tree
        rows, cols, vals = [], [], []
        for bi, name in enumerate(tree.names):
            mine = np.flatnonzero(self.branch_index == bi)
            s_i = self.arclength[mine]
            # d = s_j - s_i + shift: the child starts where this branch ends, this
            # branch starts where the parent ends
            groups = [(bi, 0.0)] + [(tree.index(c), tree[name].length)
                                    for c in tree.children(name)]
            parent = tree.parent(name)
            if parent is not None:
                groups.append((tree.index(parent), -tree[parent].length))
            for bj, shift in groups:
                other = np.flatnonzero(self.branch_index == bj)
                d = self.arclength[other][None, :] - s_i[:, None] + shift
                r, c = np.nonzero(np.abs(d) <= SHIFT_REACH_MM)
                rows.append(mine[r])
                cols.append(other[c])
                vals.append(d[r, c] + _OFFSET)
        return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                          np.concatenate(cols))),
                                 shape=(self.size, self.size))

    # -- state ---------------------------------------------------------------------
    def reset(self, branch: str | None = None, insertion_depth: float | None = None) -> None:
        """Spread the belief over ``branch`` (default the root), or concentrate it at
        ``insertion_depth`` along it (within ``depth_sigma_mm``)."""
        name = branch if branch is not None else self.tree.root
        on = self.branch_index == self.tree.index(name)
        p = on.astype(np.float64)
        if insertion_depth is not None:
            s0 = float(insertion_depth) * self.tree[name].length
            p = p * np.exp(-0.5 * ((self.arclength - s0) / self.settings.depth_sigma_mm) ** 2)
        self.probability = p / p.sum()
        self.forget_frames()

    def concentrate(self, position: FloatArray) -> None:
        """Put the belief on the places within a few spacings of ``position`` (mm)."""
        d = np.linalg.norm(self.positions - np.asarray(position, dtype=np.float64)[None], axis=1)
        p = np.exp(-0.5 * (d / max(self.settings.position_sigma_mm, 1e-6)) ** 2) + 1e-12
        self.probability = p / p.sum()
        self.forget_frames()

    # -- the frames' record (late proposals) ------------------------------------------
    def begin_frame(self, index: int) -> None:
        """Frame ``index`` starts (indices increase; gaps are dropped frames): what
        the belief does until the next call is recorded for late proposals
        (``max_lag_frames`` > 0; nothing is kept otherwise)."""
        if self._frames.maxlen == 1:
            return
        if self._frames and index <= self._frames[-1].index:
            self._frames.clear()  # a new stream of frames: nothing to replay under
        self._frames.append(_FrameRecord(int(index), self.probability.copy()))

    def forget_frames(self) -> None:
        """Drop the frames' record (the belief was set from outside: a start, a
        restored checkpoint); a late proposal then applies to the current frame."""
        self._frames.clear()

    def _step(self, step: tuple[str, Any]) -> None:
        """Apply one step to the belief and record it in the current frame's record."""
        self.probability = self._applied(self.probability, step)
        if self._frames:
            self._frames[-1].steps.append(step)

    def _applied(self, p: FloatArray, step: tuple[str, Any]) -> FloatArray:
        kind, arg = step
        if kind == "predict":
            return self._predicted(p, arg)
        if kind == "advance":
            return self._advanced(p, *arg)
        if kind == "flatten":
            return (1.0 - arg) * p + arg / self.size
        q = p * arg  # "likelihood"
        total = float(q.sum())
        return q / total if total > 0 else np.full(self.size, 1.0 / self.size)

    # -- motion ----------------------------------------------------------------------
    def predict(self, frames: int = 1) -> None:
        """Advance the belief by ``frames`` frame intervals of motion."""
        self._step(("predict", max(0, int(frames))))

    def _predicted(self, p: FloatArray, frames: int) -> FloatArray:
        floor = self.settings.relocalize
        for _ in range(frames):
            p = (1.0 - floor) * (self._transition.T @ p) + floor / self.size
        return p / p.sum()

    def predict_advance(self, advance_mm: float, sigma_mm: float) -> None:
        """Advance the belief by one frame whose motion along the tree was measured:
        every place moves ``advance_mm`` (mm, + distal, into every child alike, -
        toward the root) with a Gaussian error of ``sigma_mm``, plus the uniform
        floor. The advance is clipped to ``±(SHIFT_REACH_MM - 2 sigma)``."""
        self._step(("advance", (float(advance_mm), float(sigma_mm))))

    def _advanced(self, p: FloatArray, advance_mm: float, sigma_mm: float) -> FloatArray:
        s = self.settings
        sigma = max(float(sigma_mm), 0.5 * s.spacing)
        a = float(np.clip(advance_mm, -(SHIFT_REACH_MM - 2 * sigma), SHIFT_REACH_MM - 2 * sigma))
        m = self._signed.copy()
        m.data = np.exp(-0.5 * ((m.data - _OFFSET - a) / sigma) ** 2)
        norm = np.asarray(m.sum(axis=1)).ravel()
        m = sparse.diags(1.0 / np.maximum(norm, 1e-300)) @ m
        floor = s.relocalize
        p = (1.0 - floor) * (m.T @ p) + floor / self.size
        return p / p.sum()

    def flatten(self, fraction: float) -> None:
        """Mix ``fraction`` of uniform belief in (a lost tracker's: any place again)."""
        self._step(("flatten", min(1.0, max(0.0, float(fraction)))))

    def _update(self, likelihood: FloatArray) -> None:
        self._step(("likelihood", likelihood))

    # -- evidence ------------------------------------------------------------------
    def proposal_likelihood(self, proposal: SemanticProposal) -> FloatArray | None:
        """(P,) likelihood of every place given a proposal; None when the proposal
        carries no usable branch (rejected, or a branch the map lacks)."""
        s = self.settings
        tree = self.tree
        if proposal.branch is None or proposal.branch not in tree:
            return None
        b = len(tree.names)
        if proposal.branch_posterior:
            post = np.zeros(b)
            for name, v in proposal.branch_posterior.items():
                if name in tree:
                    post[tree.index(name)] = float(v)
        else:
            post = answer_distribution(proposal.branch, proposal.confidence, tree.names)
        branch_lik = np.maximum(post, 0.0) ** s.proposal_power + s.proposal_floor
        lik = branch_lik[self.branch_index]
        for name, p in proposal.insertion_depths().items():
            if name not in tree:
                continue
            on = self._places[tree.index(name)]
            s0 = float(p) * tree[name].length
            # the evidence is about places: full at the depth the branch matched
            # best, a quarter of it elsewhere along the branch (the branch's mass is
            # not kept: a place the frame does not look like is less likely)
            along = 0.25 + np.exp(-0.5 * ((self.arclength[on] - s0) / s.depth_sigma_mm) ** 2)
            lik[on] = lik[on] * along
        lik = lik / lik.max()
        if not proposal.branch_posterior and s.answer_power != 1.0:
            lik = lik ** s.answer_power
        return np.asarray(lik)

    def observe_proposal(self, proposal: SemanticProposal) -> bool:
        """Re-weight the belief by a proposal; False (nothing changed) when it has no
        usable branch.

        A proposal is evidence about the frame it was made from
        (``proposal.frame``). When that frame is in the record
        (:meth:`begin_frame`, at most ``max_lag_frames`` back), the evidence is
        applied at that frame's end and the steps of the frames since are replayed
        on top: a late answer says where the scope *was*, and the motion since
        carries it to where it is. Otherwise it applies to the current frame."""
        lik = self.proposal_likelihood(proposal)
        if lik is None:
            return False
        frames = self._frames
        lag_from = max(1, self.settings.min_lag_frames)
        at = next((i for i in range(len(frames) - 2, -1, -1)
                   if frames[i].index == proposal.frame), None)
        if at is None or frames[-1].index - frames[at].index < lag_from:
            self._update(lik)
            return True
        frames[at].steps.append(("likelihood", lik))
        p = self._applied(frames[at + 1].start, ("likelihood", lik))
        for record in list(frames)[at + 1:]:
            record.start = p
            for step in record.steps:
                p = self._applied(p, step)
        self.probability = p
        return True

    def cost_likelihood(self, positions: FloatArray, costs: FloatArray) -> FloatArray:
        """(P,) likelihood of every place given the registration cost at poses whose
        positions (N, 3) mm lie near some places: ``exp(-(c - c_min) / temperature)``
        with c the lowest cost within ``cost_radius_mm`` of the place; places with
        no costed pose near them get the median of the costed places' likelihood
        (no evidence either way). A cost that is flat along a tube (the trachea)
        leaves the belief as it was; one that is sharp (a bifurcation) sharpens it."""
        s = self.settings
        pts = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        c = np.asarray(costs, dtype=np.float64).reshape(-1)
        d2 = ((self.positions[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
        near = d2 <= s.cost_radius_mm ** 2
        covered = near.any(axis=1)
        lik = np.ones(self.size)
        if not covered.any():
            return lik
        best = np.where(near, c[None, :], np.inf).min(axis=1)
        lik_cov = np.exp(-(best[covered] - float(c.min())) / max(s.cost_temperature, 1e-9))
        lik[covered] = lik_cov
        lik[~covered] = float(np.median(lik_cov))
        return np.asarray(lik)

    def observe_costs(self, positions: FloatArray, costs: FloatArray) -> None:
        """Re-weight the belief by the registration cost at costed poses
        (:meth:`cost_likelihood`)."""
        self._update(self.cost_likelihood(positions, costs))

    # -- reading it ----------------------------------------------------------------
    def branch_probabilities(self) -> FloatArray:
        """(B,) belief mass per branch (order of ``tree.names``)."""
        return np.asarray(np.bincount(self.branch_index, weights=self.probability,
                                      minlength=len(self.tree.names)), dtype=np.float64)

    def branch(self) -> str:
        """The branch of highest belief mass."""
        return self.tree.names[int(np.argmax(self.branch_probabilities()))]

    def mass_near(self, position: FloatArray, radius_mm: float) -> float:
        """Belief mass of the places within ``radius_mm`` of ``position``."""
        d = np.linalg.norm(self.positions - np.asarray(position, dtype=np.float64)[None], axis=1)
        return float(self.probability[d <= radius_mm].sum())

    def radius_holding(self, position: FloatArray, mass: float) -> float:
        """The smallest distance (mm) from ``position`` within which the places hold
        ``mass`` (in (0, 1]) of the belief, at least half a place spacing."""
        d = np.linalg.norm(self.positions - np.asarray(position, dtype=np.float64)[None], axis=1)
        order = np.argsort(d, kind="stable")
        held = np.cumsum(self.probability[order])
        at = min(int(np.searchsorted(held, float(mass) * held[-1])), len(order) - 1)
        return float(max(d[order[at]], 0.5 * self.settings.spacing))

    def modes(self, count: int, separation_mm: float) -> list[int]:
        """Indices of up to ``count`` places of highest belief, at least
        ``separation_mm`` apart, best first."""
        order = np.argsort(-self.probability)
        chosen: list[int] = []
        for i in order[: max(count * 50, 200)]:
            if all(np.linalg.norm(self.positions[i] - self.positions[j]) >= separation_mm
                   for j in chosen):
                chosen.append(int(i))
                if len(chosen) == count:
                    break
        return chosen

    def place_log_prior(self, positions: FloatArray) -> FloatArray:
        """(N,) log belief of the place nearest each of (N, 3) positions (mm)."""
        pts = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        d2 = ((pts[:, None, :] - self.positions[None, :, :]) ** 2).sum(axis=2)
        # a small neighbourhood, not the single nearest place: robust to the spacing
        k = np.exp(-0.5 * d2 / self.settings.spacing ** 2)
        mass = (k * self.probability[None, :]).sum(axis=1) / np.maximum(k.sum(axis=1), 1e-12)
        return np.asarray(np.log(np.maximum(mass, 1e-300)))
