"""Optimizers of the FAM cost over the 6-DoF pose.

Both search a 6-vector around the initial pose ``s0``: a translation in the
camera frame of ``s0`` (mm: x right, y down, z along the optical axis) and a
rotation vector applied on the camera side (rad), so that ``R = R0·exp(ω)`` and
``t = t0 + R0·δ``. Moves are bounded (the scope cannot jump) and so is the
number of cost evaluations (the frame budget).

- ``powell``: scipy's Powell method as in the paper; one pose per render call.
- ``batched``: a pattern search that evaluates every ± step along the six axes
  (and the best point's continuation) in *one* render call, split over threads;
  the steps shrink when no candidate improves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from breathvl.errors import BreathVLError
from breathvl.geometry import Pose
from breathvl.registration.fam import FamCost, FrameObservation
from breathvl.registration.options import DEFAULT_REGISTRATION, RegistrationOptions
from breathvl.registration.refine_prior import RefinePrior

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RegistrationResult:
    """The optimum found from one initial pose.

    Attributes:
        pose: the registered camera-to-world pose.
        cost: weighted FAM cost there; ``initial_cost`` at the initial pose.
        terms: each unweighted term at the optimum (``depth``, ``landmarks``, ``centerline``).
        evaluations: poses whose cost was computed.
        elapsed_ms: wall time of the optimization.
    """

    pose: Pose
    cost: float
    initial_cost: float
    terms: dict[str, float]
    evaluations: int
    elapsed_ms: float


class Optimizer(Protocol):
    name: str

    def optimize(self, cost: FamCost, observation: FrameObservation,
                 initial: Pose) -> RegistrationResult: ...


@dataclass(frozen=True)
class SearchSpace:
    """Bounds and initial steps of the 6-vector (3 × mm, 3 × rad)."""

    translation_bound: float = 12.0
    rotation_bound: float = 0.6
    translation_step: float = 1.5
    rotation_step: float = 0.08

    def bounds(self) -> FloatArray:
        """(6,) half-widths of the box around the initial pose."""
        return np.array([self.translation_bound] * 3 + [self.rotation_bound] * 3)

    def steps(self) -> FloatArray:
        return np.array([self.translation_step] * 3 + [self.rotation_step] * 3)


def poses_from_params(initial: Pose, params: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(N, 6) parameter vectors -> (N, 3, 3) rotations and (N, 3) positions."""
    x = np.asarray(params, dtype=np.float64).reshape(-1, 6)
    r0 = initial.rotation
    rot = np.einsum("ij,njk->nik", r0, Rotation.from_rotvec(x[:, 3:]).as_matrix())
    pos = initial.position[None, :] + x[:, :3] @ r0.T
    return rot, pos


def _result(cost: FamCost, observation: FrameObservation, initial: Pose, x: FloatArray,
            initial_cost: float, evaluations: int, t0: float) -> RegistrationResult:
    rot, pos = poses_from_params(initial, x)
    b = cost.evaluate(rot, pos, observation)
    return RegistrationResult(
        pose=Pose(rot[0], pos[0]), cost=float(b.total[0]), initial_cost=initial_cost,
        terms={"depth": float(b.depth[0]), "landmarks": float(b.landmarks[0]),
               "centerline": float(b.centerline[0])},
        evaluations=evaluations + 1, elapsed_ms=(time.perf_counter() - t0) * 1000.0)


class PowellOptimizer:
    """scipy Powell with a bounded number of cost evaluations (default: the
    :class:`~breathvl.registration.options.RegistrationOptions` budget)."""

    name = "powell"

    def __init__(self, max_evaluations: int = DEFAULT_REGISTRATION.max_evaluations,
                 space: SearchSpace | None = None,
                 xtol: float = 0.05, ftol: float = 1e-4) -> None:
        self.max_evaluations = max_evaluations
        self.space = space or SearchSpace()
        self.xtol = xtol
        self.ftol = ftol

    def optimize(self, cost: FamCost, observation: FrameObservation,
                 initial: Pose) -> RegistrationResult:
        t0 = time.perf_counter()
        scale = self.space.steps()
        evaluations = 0
        best_u, best_f = np.zeros(6), np.inf

        def f(u: FloatArray) -> float:
            nonlocal evaluations, best_u, best_f
            if evaluations >= self.max_evaluations:
                raise _BudgetSpent
            evaluations += 1
            rot, pos = poses_from_params(initial, u * scale)
            value = float(cost.evaluate(rot, pos, observation).total[0])
            if value < best_f:
                best_u, best_f = np.array(u, dtype=np.float64), value
            return value

        f0 = f(np.zeros(6))
        half = self.space.bounds() / scale
        try:
            minimize(f, np.zeros(6), method="Powell",
                     bounds=list(zip(-half, half, strict=True)),
                     options={"maxfev": self.max_evaluations, "xtol": self.xtol,
                              "ftol": self.ftol, "direc": np.eye(6)})
        except _BudgetSpent:
            pass
        return _result(cost, observation, initial, best_u * scale, f0, evaluations, t0)


class _BudgetSpent(Exception):
    """Raised inside the objective when the evaluation budget is spent."""


class BatchedPatternSearch:
    """Compass search: all 12 axis moves (plus the last successful move, doubled)
    are costed in one render call; move to the best, else halve the steps. The
    budget defaults to the :class:`~breathvl.registration.options.RegistrationOptions`
    one."""

    name = "batched"

    def __init__(self, max_evaluations: int = DEFAULT_REGISTRATION.max_evaluations,
                 space: SearchSpace | None = None,
                 min_step_fraction: float = 0.06) -> None:
        self.max_evaluations = max_evaluations
        self.space = space or SearchSpace()
        self.min_step_fraction = min_step_fraction

    def optimize(self, cost: FamCost, observation: FrameObservation,
                 initial: Pose) -> RegistrationResult:
        t0 = time.perf_counter()
        steps = self.space.steps().copy()
        bound = self.space.bounds()
        x = np.zeros(6)
        rot, pos = poses_from_params(initial, x)
        fx = float(cost.evaluate(rot, pos, observation).total[0])
        f0 = fx
        evaluations = 1
        momentum = np.zeros(6)
        axes = np.vstack([np.eye(6), -np.eye(6)])
        while evaluations < self.max_evaluations:
            cands = x + axes * steps
            if np.any(momentum):
                cands = np.vstack([cands, x + 2.0 * momentum])
            cands = np.clip(cands, -bound, bound)
            room = self.max_evaluations - evaluations
            cands = cands[:room]
            rot, pos = poses_from_params(initial, cands)
            values = cost.evaluate(rot, pos, observation).total
            evaluations += len(cands)
            best = int(np.argmin(values))
            if values[best] < fx - 1e-9:
                momentum = cands[best] - x
                x, fx = cands[best], float(values[best])
            else:
                momentum = np.zeros(6)
                steps *= 0.5
                if np.all(steps < self.min_step_fraction * self.space.steps()):
                    break
        return _result(cost, observation, initial, x, f0, evaluations, t0)


def refine_many(cost: FamCost, observation: FrameObservation, initials: list[Pose],
                max_evaluations: int, space: SearchSpace | None = None,
                min_step_fraction: float = 0.06,
                initial_costs: NDArray[np.floating] | None = None,
                prior: RefinePrior | None = None) -> list[RegistrationResult]:
    """The compass search of :class:`BatchedPatternSearch` run from several initial
    poses in lockstep: every iteration costs the 12 axis moves (and the momentum
    move) of *every* start in one render call. Each start has ``max_evaluations``
    of its own; a start whose steps have shrunk below ``min_step_fraction`` of the
    initial steps stops. ``initial_costs``: the starts' costs when the caller has
    them already (not computed again). With ``prior``
    (:class:`~breathvl.registration.refine_prior.RefinePrior`) the search minimizes
    cost + prior; the results' costs are the costs alone. Returns one result per
    initial pose, in order."""
    t0 = time.perf_counter()
    space = space or SearchSpace()
    k = len(initials)
    if k == 0:
        return []
    bound = space.bounds()
    steps = np.tile(space.steps(), (k, 1))
    x = np.zeros((k, 6))
    momentum = np.zeros((k, 6))
    rot = np.stack([p.rotation for p in initials])
    pos = np.stack([p.position for p in initials])
    if initial_costs is not None:
        fx = np.array(initial_costs, dtype=np.float64).reshape(k)
    else:
        fx = cost.evaluate(rot, pos, observation).total.astype(np.float64)
    f0 = fx.copy()
    # the prior of each start's current pose (what the search compares: fx + px)
    px = np.zeros(k) if prior is None else prior.cost(rot, pos)
    evaluations = np.ones(k, dtype=np.int64)
    active = np.ones(k, dtype=bool)
    axes = np.vstack([np.eye(6), -np.eye(6)])
    while active.any():
        owners, cands = [], []
        for i in np.flatnonzero(active):
            room = max_evaluations - int(evaluations[i])
            if room <= 0:
                active[i] = False
                continue
            c = x[i] + axes * steps[i]
            if np.any(momentum[i]):
                c = np.vstack([c, x[i] + 2.0 * momentum[i]])
            c = np.clip(c, -bound, bound)[:room]
            owners.append(np.full(len(c), i))
            cands.append(c)
        if not cands:
            break
        own = np.concatenate(owners)
        cand = np.concatenate(cands)
        r_all = np.empty((len(cand), 3, 3))
        p_all = np.empty((len(cand), 3))
        for i in np.unique(own):
            sel = own == i
            r_all[sel], p_all[sel] = poses_from_params(initials[i], cand[sel])
        values = cost.evaluate(r_all, p_all, observation).total
        pv = None if prior is None else prior.cost(r_all, p_all)
        searched = values if pv is None else values + pv
        for i in np.unique(own):
            sel = np.flatnonzero(own == i)
            evaluations[i] += len(sel)
            j = sel[int(np.argmin(searched[sel]))]
            if searched[j] < fx[i] + px[i] - 1e-9:
                momentum[i] = cand[j] - x[i]
                x[i], fx[i] = cand[j], float(values[j])
                if pv is not None:
                    px[i] = float(pv[j])
            else:
                momentum[i] = 0.0
                steps[i] *= 0.5
                if np.all(steps[i] < min_step_fraction * space.steps()):
                    active[i] = False
            if evaluations[i] >= max_evaluations:
                active[i] = False
    elapsed = (time.perf_counter() - t0) * 1000.0
    out = []
    for j, initial in enumerate(initials):
        r, p = poses_from_params(initial, x[j])
        out.append(RegistrationResult(pose=Pose(r[0], p[0]), cost=float(fx[j]),
                                      initial_cost=float(f0[j]), terms={},
                                      evaluations=int(evaluations[j]), elapsed_ms=elapsed))
    return out


OPTIMIZERS = {"powell": PowellOptimizer, "batched": BatchedPatternSearch}


def make_optimizer(name: str, **options: object) -> Optimizer:
    """The optimizer named ``name`` (``powell`` or ``batched``)."""
    if name not in OPTIMIZERS:
        raise BreathVLError(f"unknown optimizer {name!r}; known: {', '.join(OPTIMIZERS)}")
    return OPTIMIZERS[name](**options)  # type: ignore[no-any-return, arg-type]


def optimizer_for(options: RegistrationOptions) -> Optimizer:
    """The optimizer ``options`` name, with its budget."""
    return make_optimizer(options.optimizer, max_evaluations=options.max_evaluations)
