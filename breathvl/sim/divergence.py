"""CT-to-body divergence: the body the scope moves through is not the CT it is mapped to.

A :class:`BodyWarp` ``W_t`` maps a point of the CT (world) frame, mm, to where that
piece of tissue is in the patient's body at time ``t``, s. Kinds (``CaseSettings.
divergence``, ``breathvl sim case --divergence``):

* ``none`` (:class:`IdentityWarp`): the body is the CT.
* ``static`` (:class:`StaticWarp`): a smooth, time-independent warp of a few mm, as
  between a breath-hold CT and the procedure. The displacement is
  ``w2(x) * u(x)``: ``u`` a low-frequency field (a constant plus four Gaussian radial
  basis functions, sigma 35-55 % of the tree's extent, random 3-vector weights),
  ``w2`` the reach weight below with exponent 2. Scaled so that its largest size on
  the centerline is the drawn amplitude (3-6 mm for an adult tree), 0 at the top of
  the trachea.
* ``breathing`` (:class:`BreathingWarp`): periodic motion ``A * sin(2 pi t / T + phase)
  * w3(x) * e``: period ``T`` 3.5-4.5 s (about 0.25 Hz), phase uniform, direction ``e``
  caudal plus 25-50 % anterior (unit length), amplitude ``A`` 5-8 mm at the tree's
  farthest point (an adult lower-lobe periphery), about 1 mm at the carina (reach
  weight with exponent 3).
* ``both`` (:class:`ComposedWarp`): the breathing of the statically warped body,
  ``W_t = B_t o S``.

The reach weight is ``w_n(x) = min(|x - top| / extent, 1.25) ** n``: ``top`` the first
centerline point of the trachea, ``extent`` the largest distance from it to a
centerline point. Amplitudes are for an adult tree and shrink with a smaller one
(times ``min(1, extent / 190 mm)``), so a small map is strained no more than an adult
one. Every warp keeps its Jacobian near a rotation on the tree (the centerline points
and points one radius off them): a static draw whose singular values leave 1 +- 0.15
(:data:`MAX_STRAIN`) or whose determinant leaves [0.92, 1.08] (:data:`STATIC_DET`) is
drawn again; breathing's Jacobian ``I + a e grad(w3)^T`` has determinant
``1 + a e.grad(w3)``, within 1 +- 3 * 8 mm / 190 mm = [0.87, 1.13] by construction;
so ``both`` stays above 0.8 and no tissue folds.

The same seed draws the same warp; ``static`` and ``breathing`` draw from streams of
their own, so ``both`` composes exactly the warps the two single kinds draw.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.tree import CenterlineTree
from breathvl.errors import InvalidCase
from breathvl.geometry import Pose, rotation_angle

FloatArray = NDArray[np.float64]

DIVERGENCES = ("none", "breathing", "static", "both")
"""The values of ``CaseSettings.divergence``."""
NOMINAL_EXTENT_MM = 190.0
"""Distance from the top of the trachea to the farthest centerline point of an adult
tree (the phantoms: 180-200 mm); amplitudes are for this size."""
STATIC_AMPLITUDE_MM = (3.0, 6.0)
BREATHING_AMPLITUDE_MM = (5.0, 8.0)
BREATHING_PERIOD_S = (3.5, 4.5)
ANTERIOR_FRACTION = (0.25, 0.5)
REACH_CAP = 1.25
"""The reach weight stops growing at 1.25 extents (beyond every wall of the tree)."""
MAX_STRAIN = 0.15
"""Largest deviation of a singular value of the Jacobian from 1 that a draw may have
on the tree."""
STATIC_DET = (0.92, 1.08)
"""The range a static draw's Jacobian determinant must keep on the tree."""
_STATIC_SALT = 71_191  # streams of their own: not the phantom's, trajectory's, degrader's
_BREATHING_SALT = 83_777


class UnknownDivergence(InvalidCase, ValueError):
    """A ``divergence`` setting other than those in :data:`DIVERGENCES`."""


def check_divergence(kind: str) -> str:
    """``kind`` if it is one of :data:`DIVERGENCES`; raises UnknownDivergence otherwise."""
    if kind not in DIVERGENCES:
        raise UnknownDivergence(
            f"divergence must be one of {', '.join(DIVERGENCES)}, got {kind!r} (none = the "
            "body is the CT, static = a breath-hold warp, breathing = periodic motion, "
            "both = the two)")
    return kind


def _points(points: FloatArray) -> FloatArray:
    return np.asarray(points, dtype=np.float64).reshape(-1, 3)


def nearest_rotation(matrices: FloatArray) -> FloatArray:
    """(N, 3, 3) rotation parts (polar decomposition) of (N, 3, 3) matrices with a positive
    determinant: the rotations nearest them in the Frobenius norm."""
    u, _, vt = np.linalg.svd(np.asarray(matrices, dtype=np.float64))
    r = u @ vt
    flip = np.linalg.det(r) < 0  # only for a matrix that folds space (never drawn)
    if flip.any():
        u[flip, :, 2] *= -1
        r[flip] = u[flip] @ vt[flip]
    return r


def carry_normals(jacobians: FloatArray, normals: FloatArray) -> FloatArray:
    """(N, 3) unit normals of a surface after a map with (N, 3, 3) ``jacobians`` (positive
    determinant): ``J^-T n``, renormalized."""
    m = np.linalg.solve(np.swapaxes(jacobians, 1, 2), np.asarray(normals)[:, :, None])[:, :, 0]
    return m / np.linalg.norm(m, axis=1, keepdims=True)


class BodyWarp(ABC):
    """``W_t``: CT (world) points, mm -> body points, mm, at time ``t``, s."""

    kind: str = "none"

    @property
    def is_static(self) -> bool:
        """Whether ``W_t`` is the same at every ``t`` (the body needs warping once)."""
        return True

    @property
    def is_identity(self) -> bool:
        return False

    @abstractmethod
    def displace(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        """(N, 3) body points of (N, 3) CT points, mm, at time ``t``, s."""

    @abstractmethod
    def jacobian(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        """(N, 3, 3) ``dW_t/dx`` at (N, 3) CT points (row i: derivatives of body coordinate
        i), dimensionless."""

    def follow(self, points: FloatArray) -> Callable[[float], FloatArray]:
        """A function of ``t`` giving the (N, 3) body points of the fixed (N, 3) CT
        ``points`` (a mesh's vertices), with what does not change over time computed once."""
        p = _points(points).copy()
        return lambda t: self.displace(p, t)

    def follow_surface(self, vertices: FloatArray, normals: FloatArray
                       ) -> Callable[[float], tuple[FloatArray, FloatArray]]:
        """As :meth:`follow`, for a surface: a function of ``t`` giving the body positions
        of the (N, 3) CT ``vertices`` and their (N, 3) unit ``normals`` carried along, as
        the normals of the warped surface are: ``cof(J) n`` (``det(J) J^-T n``),
        renormalized."""
        v = _points(vertices).copy()
        n = _points(normals).copy()
        return lambda t: (self.displace(v, t), carry_normals(self.jacobian(v, t), n))

    def displacement(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        """(N, 3) ``W_t(x) - x``, mm."""
        p = _points(points)
        return self.displace(p, t) - p

    def carry_pose(self, pose: Pose, t: float = 0.0) -> Pose:
        """A CT-frame camera pose carried into the body: position ``W_t(p)``, orientation
        the rotation part of ``W_t``'s Jacobian at ``p`` times the CT rotation (the scope
        moves and turns with the tissue around it)."""
        p = pose.position[None, :]
        rot = nearest_rotation(self.jacobian(p, t))[0]
        return Pose(rot @ pose.rotation, self.displace(p, t)[0])

    def inverse(self, points: FloatArray, t: float = 0.0, tolerance: float = 1e-9,
                max_iterations: int = 60) -> FloatArray:
        """(N, 3) CT points whose body points at ``t`` are the (N, 3) ``points``, mm
        (fixed-point iteration ``x <- y - (W_t(x) - x)``, which contracts because the
        displacement's gradient stays below :data:`MAX_STRAIN`)."""
        y = _points(points)
        x = y.copy()
        for _ in range(max_iterations):
            nxt = y - self.displacement(x, t)
            if np.max(np.abs(nxt - x), initial=0.0) < tolerance:
                return nxt
            x = nxt
        return x

    def carry_pose_back(self, pose: Pose, t: float = 0.0) -> Pose:
        """The inverse of :meth:`carry_pose`: a body-frame pose carried into the CT."""
        p = self.inverse(pose.position[None, :], t)
        rot = nearest_rotation(self.jacobian(p, t))[0]
        return Pose(rot.T @ pose.rotation, p[0])

    @abstractmethod
    def describe(self) -> dict[str, object]:
        """The warp's parameters, as written to case.json under ``divergence``."""


class IdentityWarp(BodyWarp):
    """``none``: the body is the CT."""

    kind = "none"

    @property
    def is_identity(self) -> bool:
        return True

    def displace(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        return _points(points).copy()

    def jacobian(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        return np.broadcast_to(np.eye(3), (len(_points(points)), 3, 3)).copy()

    def carry_pose(self, pose: Pose, t: float = 0.0) -> Pose:
        return pose

    def describe(self) -> dict[str, object]:
        return {"kind": self.kind}


@dataclass(frozen=True, eq=False)
class Reach:
    """How far a point is along the tree, as the weight ``min(|x - top| / extent, cap)^n``.

    Attributes:
        top: (3,) float64, mm, CT frame: the first centerline point of the trachea.
        extent: mm, the largest distance from ``top`` to a centerline point.
        cap: the weight stops growing at ``cap`` extents.
    """

    top: FloatArray
    extent: float
    cap: float = REACH_CAP

    @staticmethod
    def of(tree: CenterlineTree) -> Reach:
        top = np.asarray(tree[tree.root].points[0], dtype=np.float64)
        pts = np.concatenate([b.points for b in tree])
        extent = float(np.linalg.norm(pts - top, axis=1).max())
        if extent <= 0:
            raise InvalidCase("cannot warp a tree of zero extent")
        return Reach(top, extent)

    def weight(self, points: FloatArray, exponent: int) -> FloatArray:
        """(N,) weight in [0, cap ** exponent] at (N, 3) points."""
        s = np.linalg.norm(_points(points) - self.top, axis=1) / self.extent
        return np.minimum(s, self.cap) ** exponent

    def gradient(self, points: FloatArray, exponent: int) -> FloatArray:
        """(N, 3) gradient of :meth:`weight`, per mm (0 beyond the cap; exponent >= 2)."""
        d = _points(points) - self.top
        s = np.linalg.norm(d, axis=1) / self.extent
        g = (exponent * s ** (exponent - 2))[:, None] * d / self.extent ** 2
        g[s >= self.cap] = 0.0
        return g


@dataclass(frozen=True, eq=False)
class StaticWarp(BodyWarp):
    """``static``: ``W(x) = x + w2(x) (bias + sum_k weights_k g_k(x))``, time-independent.

    Attributes:
        reach: the reach weight (exponent 2).
        centres: (K, 3) float64, mm, CT frame: centres of the Gaussian basis functions.
        sigma: mm, their width.
        weights: (K, 3) float64, mm: their displacement vectors.
        bias: (3,) float64, mm: the constant part of the field.
        amplitude: mm, the largest displacement on the centerline.
    """

    reach: Reach
    centres: FloatArray
    sigma: float
    weights: FloatArray
    bias: FloatArray
    amplitude: float
    kind = "static"
    exponent = 2

    def _field(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        # einsum, not matmul: a multi-threaded BLAS is slow on (N, 3) x (3, K) products
        c = self.centres
        sq = ((p ** 2).sum(axis=1)[:, None] - 2.0 * np.einsum("nj,kj->nk", p, c)
              + (c ** 2).sum(axis=1)[None, :])
        g = np.exp(-np.maximum(sq, 0.0) / (2.0 * self.sigma ** 2))  # (N, K)
        return self.bias + np.einsum("nk,ki->ni", g, self.weights), g

    def displace(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        p = _points(points)
        u, _ = self._field(p)
        return p + self.reach.weight(p, self.exponent)[:, None] * u

    def jacobian(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        p = _points(points)
        u, g = self._field(p)
        w = self.reach.weight(p, self.exponent)
        dw = self.reach.gradient(p, self.exponent)
        d = p[:, None, :] - self.centres[None, :, :]
        dg = -(g / self.sigma ** 2)[:, :, None] * d  # (N, K, 3): gradient of each g_k
        du = np.einsum("ki,nkj->nij", self.weights, dg)  # (N, 3, 3)
        return np.eye(3) + u[:, :, None] * dw[:, None, :] + w[:, None, None] * du

    def describe(self) -> dict[str, object]:
        return {"amplitude_mm": round(self.amplitude, 3), "rbf_count": len(self.centres),
                "rbf_sigma_mm": round(self.sigma, 2), "reach_exponent": self.exponent}


@dataclass(frozen=True, eq=False)
class BreathingWarp(BodyWarp):
    """``breathing``: ``W_t(x) = x + amplitude sin(2 pi t / period + phase) w3(x) direction``.

    Attributes:
        reach: the reach weight (exponent 3).
        amplitude: mm, the largest displacement at the tree's farthest centerline point.
        period: s.
        phase: radians at t = 0.
        direction: (3,) float64, unit, CT frame: the motion at a positive sine (caudal
            and anterior: inspiration).
    """

    reach: Reach
    amplitude: float
    period: float
    phase: float
    direction: FloatArray
    kind = "breathing"
    exponent = 3

    @property
    def is_static(self) -> bool:
        return False

    def cycle(self, t: float) -> float:
        """The breathing cycle at ``t``, in [-1, 1] (zero mean over a period)."""
        return float(np.sin(2.0 * np.pi * t / self.period + self.phase))

    def displace(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        p = _points(points)
        a = self.amplitude * self.cycle(t)
        return p + (a * self.reach.weight(p, self.exponent))[:, None] * self.direction

    def follow(self, points: FloatArray) -> Callable[[float], FloatArray]:
        p = _points(points).copy()
        step = self.amplitude * self.reach.weight(p, self.exponent)[:, None] * self.direction
        return lambda t: p + self.cycle(t) * step

    def follow_surface(self, vertices: FloatArray, normals: FloatArray
                       ) -> Callable[[float], tuple[FloatArray, FloatArray]]:
        # J = I + a e g^T, so J^-T n = n - a g (e.n) / (1 + a e.g) (Sherman-Morrison)
        moving = self.follow(vertices)
        v = _points(vertices)
        n = _points(normals).copy()
        g = self.reach.gradient(v, self.exponent)
        eg = (g * self.direction).sum(axis=1)
        g_en = g * (n * self.direction).sum(axis=1)[:, None]

        def at(t: float) -> tuple[FloatArray, FloatArray]:
            a = self.amplitude * self.cycle(t)
            m = n - (a / (1.0 + a * eg))[:, None] * g_en
            return moving(t), m / np.linalg.norm(m, axis=1, keepdims=True)

        return at

    def jacobian(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        p = _points(points)
        a = self.amplitude * self.cycle(t)
        dw = self.reach.gradient(p, self.exponent)
        return np.eye(3) + a * self.direction[None, :, None] * dw[:, None, :]

    def describe(self) -> dict[str, object]:
        return {"amplitude_mm": round(self.amplitude, 3), "period_s": round(self.period, 3),
                "phase_rad": round(self.phase, 4),
                "direction": [round(float(x), 4) for x in self.direction],
                "reach_exponent": self.exponent}


@dataclass(frozen=True, eq=False)
class ComposedWarp(BodyWarp):
    """``both``: ``W_t = breathing_t o static``."""

    static: StaticWarp
    breathing: BreathingWarp
    kind = "both"

    @property
    def is_static(self) -> bool:
        return False

    def displace(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        return self.breathing.displace(self.static.displace(points), t)

    def follow(self, points: FloatArray) -> Callable[[float], FloatArray]:
        return self.breathing.follow(self.static.displace(points))

    def follow_surface(self, vertices: FloatArray, normals: FloatArray
                       ) -> Callable[[float], tuple[FloatArray, FloatArray]]:
        v = _points(vertices)
        return self.breathing.follow_surface(
            self.static.displace(v), carry_normals(self.static.jacobian(v), _points(normals)))

    def jacobian(self, points: FloatArray, t: float = 0.0) -> FloatArray:
        p = _points(points)
        return self.breathing.jacobian(self.static.displace(p), t) @ self.static.jacobian(p)

    def describe(self) -> dict[str, object]:
        return {"static": self.static.describe(), "breathing": self.breathing.describe()}


def _with_kind(warp: BodyWarp, reach: Reach) -> dict[str, object]:
    d: dict[str, object] = {"kind": warp.kind}
    if warp.kind == "static":
        d["static"] = warp.describe()
    elif warp.kind == "breathing":
        d["breathing"] = warp.describe()
    else:
        d.update(warp.describe())
    d["reach"] = {"top": [round(float(x), 3) for x in reach.top],
                  "extent_mm": round(reach.extent, 2), "cap": reach.cap}
    return d


def _check_points(tree: CenterlineTree) -> FloatArray:
    """Centerline points and points one radius off them along the six axis directions."""
    pts = np.concatenate([b.points for b in tree])
    radii = np.concatenate([b.radii for b in tree])
    offsets = np.concatenate([np.eye(3), -np.eye(3)])
    wall = (pts[:, None, :] + radii[:, None, None] * offsets[None]).reshape(-1, 3)
    return np.concatenate([pts, wall])


def strain(warp: BodyWarp, points: FloatArray, t: float = 0.0) -> float:
    """Largest ``|singular value - 1|`` of the Jacobian of ``warp`` at (N, 3) points."""
    sv = np.linalg.svd(warp.jacobian(points, t), compute_uv=False)
    return float(np.abs(sv - 1.0).max(initial=0.0))


def _size_scale(reach: Reach) -> float:
    return min(1.0, reach.extent / NOMINAL_EXTENT_MM)


def draw_static(tree: CenterlineTree, seed: int, tries: int = 50) -> StaticWarp:
    """The static warp of ``seed`` for ``tree`` (see the module docstring)."""
    reach = Reach.of(tree)
    rng = np.random.default_rng(seed + _STATIC_SALT)
    cl = np.concatenate([b.points for b in tree])
    check = _check_points(tree)
    amplitude = float(rng.uniform(*STATIC_AMPLITUDE_MM)) * _size_scale(reach)
    for _ in range(tries):
        k = 4
        centres = cl[rng.integers(0, len(cl), k)] + rng.normal(0.0, 0.15 * reach.extent, (k, 3))
        sigma = float(rng.uniform(0.35, 0.55)) * reach.extent
        weights = rng.normal(size=(k, 3))
        bias = 0.5 * rng.normal(size=3)
        raw = StaticWarp(reach, centres, sigma, weights, bias, amplitude)
        size = float(np.linalg.norm(raw.displacement(cl), axis=1).max())
        if size <= 1e-9:
            continue
        s = amplitude / size
        warp = StaticWarp(reach, centres, sigma, weights * s, bias * s, amplitude)
        det = np.linalg.det(warp.jacobian(check))
        if (strain(warp, check) <= MAX_STRAIN and det.min() >= STATIC_DET[0]
                and det.max() <= STATIC_DET[1]):
            return warp
    raise InvalidCase(f"no smooth static warp within {tries} draws for seed {seed}")


def _anterior(tree: CenterlineTree) -> FloatArray:
    """The anterior direction in the tree's patient frame (RAS unless it says LPS)."""
    return np.array([0.0, -1.0, 0.0]) if tree.orientation == "LPS" else np.array([0.0, 1.0, 0.0])


def draw_breathing(tree: CenterlineTree, seed: int) -> BreathingWarp:
    """The breathing motion of ``seed`` for ``tree`` (see the module docstring); the CT
    frame's +z is superior (RAS and LPS alike)."""
    reach = Reach.of(tree)
    rng = np.random.default_rng(seed + _BREATHING_SALT)
    amplitude = float(rng.uniform(*BREATHING_AMPLITUDE_MM)) * _size_scale(reach)
    period = float(rng.uniform(*BREATHING_PERIOD_S))
    phase = float(rng.uniform(0.0, 2.0 * np.pi))
    e = np.array([0.0, 0.0, -1.0]) + float(rng.uniform(*ANTERIOR_FRACTION)) * _anterior(tree)
    return BreathingWarp(reach, amplitude, period, phase, e / np.linalg.norm(e))


def make_warp(kind: str, tree: CenterlineTree, seed: int) -> BodyWarp:
    """The body warp ``kind`` (one of :data:`DIVERGENCES`) of ``seed`` for the CT ``tree``.

    Raises:
        UnknownDivergence: another kind.
    """
    check_divergence(kind)
    if kind == "none":
        return IdentityWarp()
    if kind == "static":
        return draw_static(tree, seed)
    if kind == "breathing":
        return draw_breathing(tree, seed)
    return ComposedWarp(draw_static(tree, seed), draw_breathing(tree, seed))


def describe_warp(warp: BodyWarp, tree: CenterlineTree) -> dict[str, object]:
    """``kind``, the parameters of each part and the reach, as written to case.json."""
    if warp.is_identity:
        return {"kind": "none"}
    return _with_kind(warp, Reach.of(tree))


def scope_statistics(warp: BodyWarp, poses: list[Pose], times: FloatArray
                     ) -> dict[str, object]:
    """How far the warp moved the scope: per frame ``|W_t(p) - p|`` at the CT scope
    positions, the angle of the rotation it turned the scope by, and the Jacobian's
    determinant there; summaries plus the per-frame displacement, mm."""
    disp = np.zeros(len(poses))
    angle = np.zeros(len(poses))
    det = np.ones(len(poses))
    for f, (pose, t) in enumerate(zip(poses, times, strict=True)):
        p = pose.position[None, :]
        disp[f] = float(np.linalg.norm(warp.displacement(p, float(t))))
        j = warp.jacobian(p, float(t))
        det[f] = float(np.linalg.det(j[0]))
        angle[f] = np.degrees(rotation_angle(np.eye(3), nearest_rotation(j)[0]))

    def summary(x: FloatArray) -> dict[str, float]:
        return {"mean": round(float(x.mean()), 3), "median": round(float(np.median(x)), 3),
                "p95": round(float(np.percentile(x, 95)), 3), "max": round(float(x.max()), 3)}

    return {"displacement_mm": summary(disp), "rotation_deg": summary(angle),
            "jacobian_det": {"min": round(float(det.min()), 4),
                             "max": round(float(det.max()), 4)},
            "per_frame_displacement_mm": [round(float(x), 3) for x in disp]}
