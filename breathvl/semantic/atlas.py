"""The embedded semantic backend ("atlas"): no weights, works for any patient's map.

Construction (once per map). A patient-specific *atlas* of virtual views is
rendered along every branch's centerline: points every ``spacing`` mm, at each the
centerline point and lateral offsets (fractions of the local radius), each looking
along the tangent and along a ring of tilted directions. A view is not a full image
but ``rings × angles`` rays on a polar grid about the principal point, inside the
image's inscribed circle: a roll of the scope about its optical axis is then a cyclic
shift along the angle, so every roll (steps of 360°/``angles``) is scored without
being rendered. All rays of a chunk of views go to Embree in one call, chunks on
parallel threads. What a view stores is the *expected response of the depth
estimator* there (:data:`~breathvl.perception.depth.SHADING_RESPONSE` for the shading estimator, z-depth for
any other), as a descriptor: log, clipped at ``log(max_depth_ratio)`` above its
minimum (relative depth has no scale and black lumens saturate), zero-mean.

Run time (every proposal). The frame's relative depth (the injected
:class:`~breathvl.perception.base.DepthEstimator`) is sampled at the same polar rays
(where the undistorted rays land in the frame: this is the undistortion) and made
into the same descriptor. Its distance to an atlas entry at its best roll is the
mean squared difference ``msd`` of the log-depths; the entry likelihood is
``exp(-(msd - msd_min) / temperature)``. Scoring every entry at every roll would be
``angles`` matrix products; instead a roll-invariant lower bound (the distance of
the angular Fourier magnitudes, Parseval) is one product, and only the entries whose
bound lies within ``prune_cutoff`` temperatures of the best are scored exactly (the
others' likelihood, below e^-cutoff each, is taken as 0).

A branch's likelihood is the sum over its entries: every atlas position is an
equally likely place for the scope, so a long branch weighs more, as the scope
spends more time in it. The posterior multiplies that by the motion-context prior
(:meth:`AtlasBackend.prior`: by tree distance from the context's current branch;
uniform without a context). The proposal: the branch of highest posterior; its
insertion depth the likelihood-weighted mean ``p`` of that branch's ``top_k`` best
entries; landmarks the branches visible from the best entry's pose (defined as the
ground-truth labels are); confidence the winner's posterior mass.

Where the views are placed, their polar rays and the descriptors are pure functions
in :mod:`breathvl.semantic.atlas_views`; this module renders and matches the atlas.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import CenterlineTree
from breathvl.geometry import Intrinsics, Pose, rotate_rays
from breathvl.perception.base import (
    Z_DEPTH_RESPONSE,
    DepthEstimator,
    DepthResponse,
    check_frame,
    response_along_rays,
)
from breathvl.semantic.atlas_views import angular_spectrum, describe, polar_grid, view_poses
from breathvl.semantic.context import MotionContext
from breathvl.semantic.proposal import POSTERIOR_FLOOR, ProposedLandmark, SemanticProposal

FloatArray = NDArray[np.float64]
NAME = "atlas"

_MAX_DEPTH = 120.0
"""Distance given to rays that leave the mesh (open ends) and the cap on every
distance, mm (as DepthRenderer)."""
_FIRST = 256
"""Entries of lowest bound scored exactly first, to fix the pruning cut-off."""


@dataclass(frozen=True)
class AtlasSettings:
    """Parameters of the atlas backend (defaults measured on phantom cases 102-103).

    Attributes:
        spacing: distance between atlas points along each centerline, mm.
        min_per_branch: fewest atlas points on a branch.
        lateral: offsets of the extra positions from the centerline, in local radii.
        lateral_azimuths: positions per offset, evenly spread around the centerline.
        tilt_deg: tilts of the extra view directions from the tangent, degrees.
        tilt_azimuths: directions per tilt (0 = tangent only).
        rings, angles: the polar grid of a view; ``angles`` also sets the roll
            resolution (360° / angles).
        max_depth_ratio: relative depth is clipped at this multiple of the nearest
            sample before the log (the shading estimator floors black lumens so).
        frame_blur_px: Gaussian blur of the estimated depth before sampling, px.
        temperature: the entry likelihood is exp(-Δmsd / temperature); calibrates
            the confidence.
        prune_cutoff: entries whose lower bound is more than this many temperatures
            worse than the best are not scored exactly (likelihood 0). 8 against 12:
            the same branch accuracy on case 105, a third less latency.
        prior_hops: prior weight of a branch by its tree distance (edges) from the
            context's current branch: index 0 = the current branch, 1 = its parent
            and children, 2 = two hops; farther branches get ``prior_far``. The
            scope rarely changes branch between proposals, so the current branch
            is favoured. Stronger weights (1, 0.2, 0.02, far 0.002: toward echoing
            the context) score higher against ground-truth contexts, but in the
            tracker, whose context comes from its own estimates, they lock in its
            errors: on the first 450 frames of bench cases 101/102/103, breath-vl's
            ATE was 11.8/47.7/20.4 mm with those and 7.8/11.9/17.3 mm with these.
        prior_far: prior weight of every branch beyond ``prior_hops``; > 0 so that a
            proposal can still leave a wrong context.
        top_k: best entries of the winning branch averaged for the insertion depth.
        min_frame_std: a frame whose grey level varies less than this (std at a
            quarter of its size, 0-255) is rejected as ``flat_frame`` (blank, black,
            saturated); labelled phantom frames have at least 10.
        min_contrast: a frame whose descriptor varies less than this (std, log units)
            is rejected as ``uninformative_depth``. (A uniform frame still gives 0.083
            through the shading estimator, from its vignetting correction; about 1 %
            of the labelled phantom frames fall below 0.1.)
        landmark_max_distance, min_lumen_px: which visible branches are proposed as
            landmarks (the ground-truth labels use 60 mm and 3 px).
        threads: ray-casting threads at construction; ``None`` = one per CPU.
        max_radius_px: the polar grid stays within this distance of the principal
            point, px (``None``: the image's inscribed circle): a real scope's field
            of view (:meth:`~breathvl.io.optics.ScopeOptics.fov_radius`), so that
            neither the views nor the frame are sampled outside it.
    """

    spacing: float = 1.5
    min_per_branch: int = 3
    lateral: tuple[float, ...] = (0.2, 0.4, 0.6)
    lateral_azimuths: int = 6
    tilt_deg: tuple[float, ...] = (12.0,)
    tilt_azimuths: int = 4
    rings: int = 8
    angles: int = 24
    max_depth_ratio: float = 20.0
    frame_blur_px: float = 1.5
    temperature: float = 0.005
    prune_cutoff: float = 8.0
    prior_hops: tuple[float, ...] = (1.0, 0.5, 0.1)
    prior_far: float = 0.02
    top_k: int = 8
    min_frame_std: float = 4.0
    min_contrast: float = 0.05
    landmark_max_distance: float = 60.0
    min_lumen_px: float = 3.0
    threads: int | None = None
    max_radius_px: float | None = None

    @staticmethod
    def for_self_context() -> AtlasSettings:
        """Settings for a context made of the backend's *own* answers (the
        ``semantic-only`` method: no registration checks them): a milder prior
        (current branch 1, one edge 0.8, two edges 0.3, farther 0.1), since a wrong
        answer feeds the next context. Branch accuracy of semantic-only over bench
        cases 101-105: 0.598 with the tracker's prior, 0.685 with this one, 0.646
        with no context at all."""
        return AtlasSettings(prior_hops=(1.0, 0.8, 0.3), prior_far=0.1)


@dataclass(frozen=True)
class AtlasMatch:
    """The posterior of one depth map and the entry scores behind it.

    Attributes:
        posterior: (B,) over the tree's branches (order of ``tree.names``), sums to 1.
        likelihood: (N,) entry likelihoods, 1 for the best entry, 0 where pruned.
        roll_index: (N,) best roll of each entry, in steps of 360°/angles.
        contrast: std of the frame's descriptor, log units.
    """

    posterior: FloatArray
    likelihood: FloatArray
    roll_index: NDArray[np.int64]
    contrast: float


class AtlasBackend:
    """Semantic proposals by matching the frame's depth against rendered views.

    Args:
        amap: the patient's airway map (with landmark points, for the landmarks).
        intrinsics: the scope's camera (full resolution, with its distortion).
        depth_estimator: frame -> relative depth; ``None`` = the shading estimator
            (:class:`breathvl.perception.depth.ShadingDepthEstimator`).
        settings: see :class:`AtlasSettings`.
        undistort_depth: whether the estimator's map is in the distorted frame's
            geometry (then the polar rays are looked up through the distortion);
            ``None`` = yes when the camera has distortion and the estimator does not
            undistort (its ``undistorts`` attribute).
        depth_response: what the estimator returns (:class:`DepthResponse`);
            ``None`` = the estimator's own ``response`` (z-depth when it has none).

    Attributes:
        build_seconds: wall time of the construction (rendering the atlas), s.
    """

    name = NAME

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics,
                 depth_estimator: DepthEstimator | None = None,
                 settings: AtlasSettings | None = None,
                 undistort_depth: bool | None = None,
                 depth_response: DepthResponse | None = None) -> None:
        t0 = time.perf_counter()
        self.amap = amap
        self.tree: CenterlineTree = amap.tree
        self.intrinsics = intrinsics
        self.settings = s = settings or AtlasSettings()
        if depth_estimator is None:
            from breathvl.perception.depth import ShadingDepthEstimator

            depth_estimator = ShadingDepthEstimator(intrinsics)
        self.depth_estimator = depth_estimator
        if undistort_depth is None:
            undistort_depth = not getattr(depth_estimator, "undistorts", False)
        self._undistort = bool(undistort_depth) and intrinsics.has_distortion
        if depth_response is None:
            depth_response = getattr(depth_estimator, "response", Z_DEPTH_RESPONSE)
        self.depth_response = DepthResponse(*(float(v) for v in depth_response))
        self._rays, self._sample_maps = polar_grid(intrinsics, s.rings, s.angles,
                                                   distorted=self._undistort,
                                                   max_radius_px=s.max_radius_px)
        self._hops = hop_matrix(self.tree)
        rot, pos, branch, depth = view_poses(
            amap, spacing=s.spacing, min_per_branch=s.min_per_branch, lateral=s.lateral,
            lateral_azimuths=s.lateral_azimuths, tilt_deg=s.tilt_deg,
            tilt_azimuths=s.tilt_azimuths)
        desc = self._render(rot, pos)
        self._rotations = rot
        self._positions = pos
        self._branch = branch
        # the entries of branch i, in entry order
        self._entries_of = [np.flatnonzero(branch == i) for i in range(len(self.tree))]
        self._depth = depth
        self._desc = desc
        self._sq_norms = np.einsum("ij,ij->i", desc, desc, dtype=np.float64)
        self._spectra = angular_spectrum(desc, s.rings, s.angles).astype(np.float32)
        self.build_seconds = time.perf_counter() - t0

    @property
    def size(self) -> int:
        """Number of atlas entries (positions × directions; rolls come free)."""
        return len(self._branch)

    # -- construction ---------------------------------------------------------------
    def _render(self, rotations: FloatArray, positions: FloatArray,
                chunk: int = 2048) -> NDArray[np.float32]:
        """(N, rings * angles) descriptors of N views: the expected estimator response
        d^a · cos(incidence)^b · cos(ray angle)^c at the polar rays, ``(a, b, c) =
        depth_response``, d the distance along the ray (mm, misses ``_MAX_DEPTH``),
        through :func:`~breathvl.semantic.atlas_views.describe`. Chunks run on
        parallel threads (Embree and numpy release the GIL)."""
        rays = self._rays
        caster = self.amap.raycaster
        normals = np.asarray(self.amap.mesh.face_normals, dtype=np.float64)
        out = np.empty((len(rotations), len(rays)), dtype=np.float32)

        def one(start: int) -> None:
            rot = rotations[start:start + chunk]
            dirs = rotate_rays(rot, rays).reshape(-1, 3)
            origins = np.repeat(positions[start:start + chunk], len(rays), axis=0)
            dist, prim = caster.cast(origins, dirs)
            q = response_along_rays(self.depth_response, np.minimum(dist, _MAX_DEPTH), dirs,
                                    prim, normals, np.tile(rays[:, 2], len(rot)))
            desc, _ = describe(q.reshape(len(rot), -1), self.settings.max_depth_ratio)
            out[start:start + chunk] = desc

        caster.cast(positions[:1], rotations[:1, :, 2])  # commits the BVH once
        workers = self.settings.threads or os.cpu_count() or 1
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(one, range(0, len(rotations), chunk)))
        return out

    def frame_samples(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        """The frame's relative depth at the atlas's polar rays, (D,) float32.

        The estimator's map is blurred and looked up where the undistorted rays land
        in it: in the distorted frame when ``undistort_depth`` (this is the
        undistortion, at the samples only), else on the pinhole grid."""
        z = np.asarray(self.depth_estimator.estimate(frame), dtype=np.float32)
        blur = self.settings.frame_blur_px
        if blur > 0:
            z = np.asarray(cv2.GaussianBlur(z, (0, 0), blur), dtype=np.float32)
        mx, my = self._sample_maps
        out = cv2.remap(z, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out, dtype=np.float32).reshape(-1)

    # -- matching -------------------------------------------------------------------
    def _msd(self, desc: FloatArray, entries: NDArray[np.int64]
             ) -> tuple[FloatArray, NDArray[np.int64]]:
        """Mean squared difference of ``desc`` to ``entries`` at their best roll, and
        that roll (the frame equals the entry shifted by that many angle steps)."""
        s = self.settings
        grid = desc.reshape(s.rings, s.angles)
        shifts = np.stack([np.roll(grid, -k, axis=1).ravel() for k in range(s.angles)],
                          axis=1).astype(np.float32)                # (D, angles)
        dot = self._desc[entries] @ shifts                           # (n, angles)
        roll = np.argmax(dot, axis=1)
        best = dot[np.arange(len(dot)), roll].astype(np.float64)
        msd = (self._sq_norms[entries] + float(desc @ desc) - 2.0 * best) / len(desc)
        return msd, roll.astype(np.int64)

    def match(self, samples: NDArray[np.floating[Any]], context: MotionContext | None
              ) -> AtlasMatch:
        """Posterior over branches for (D,) relative depth at the polar rays
        (:meth:`frame_samples`) and a motion context (``None``: uniform prior)."""
        s = self.settings
        desc2, contrast = describe(np.asarray(samples).reshape(1, -1), s.max_depth_ratio)
        desc = desc2[0]
        n, d = self.size, len(desc)
        spec = angular_spectrum(desc2, s.rings, s.angles)[0].astype(np.float32)
        bound = (self._sq_norms + float(spec @ spec) - 2.0 * (self._spectra @ spec)) / d
        # exact scores for the most promising entries fix the cut-off for the rest
        first = np.argpartition(bound, min(n - 1, _FIRST))[: min(n, _FIRST)]
        msd_first, _ = self._msd(desc, first)
        cut = float(msd_first.min()) + s.prune_cutoff * s.temperature
        cand = np.flatnonzero(bound <= cut)
        msd, roll = self._msd(desc, cand)
        lik = np.zeros(n)
        lik[cand] = np.exp(-(msd - msd.min()) / s.temperature)
        rolls = np.zeros(n, dtype=np.int64)
        rolls[cand] = roll
        branch_lik = np.bincount(self._branch, weights=lik, minlength=len(self.tree))
        post = branch_lik * self.prior(context)
        total = float(post.sum())
        post = post / total if total > 0 else np.full(len(post), 1.0 / len(post))
        return AtlasMatch(post, lik, rolls, float(contrast[0]))

    def prior(self, context: MotionContext | None) -> FloatArray:
        """(B,) prior over the tree's branches (order of ``tree.names``), sums to 1.

        Uniform without a context (or one whose current branch the tree lacks);
        else ``prior_hops[h]`` for branches ``h`` tree edges from the context's
        current branch, ``prior_far`` beyond."""
        s = self.settings
        b = len(self.tree)
        current = context.current if context is not None else None
        if current is None or current not in self.tree:
            return np.full(b, 1.0 / b)
        hops = self._hops[self.tree.index(current)]
        weights = np.full(b, s.prior_far)
        for h, w in enumerate(s.prior_hops):
            weights[hops == h] = w
        return weights / weights.sum()

    def entry_pose(self, entry: int, roll_index: int = 0) -> Pose:
        """Camera pose of atlas entry ``entry`` rolled by ``roll_index`` angle steps:
        a frame whose polar samples equal the entry's shifted by k steps was taken
        with the camera rolled by -k steps about its optical axis."""
        roll = -2.0 * np.pi * roll_index / self.settings.angles
        rot = self._rotations[entry] @ Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()
        return Pose(rot, self._positions[entry])

    def entry(self, entry: int) -> tuple[str, float]:
        """(branch name, insertion depth p) of atlas entry ``entry``."""
        return self.tree.names[int(self._branch[entry])], float(self._depth[entry])

    # -- the backend protocol -------------------------------------------------------
    def propose(self, frame: NDArray[np.uint8], frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        """See :class:`breathvl.semantic.backend.SemanticBackend`. Raises BadFrame."""
        t0 = time.perf_counter()
        k = self.intrinsics
        frame = check_frame(frame, k.width, k.height)
        s = self.settings
        small = cv2.resize(frame.mean(axis=2, dtype=np.float32),
                           (max(1, k.width // 4), max(1, k.height // 4)),
                           interpolation=cv2.INTER_AREA)
        if float(np.std(small)) < s.min_frame_std:
            return SemanticProposal.rejection(
                "flat_frame", frame_index, (time.perf_counter() - t0) * 1e3, NAME,
                description="the frame is blank, black or saturated")
        m = self.match(self.frame_samples(frame), context)
        if not np.isfinite(m.contrast) or m.contrast < s.min_contrast:
            return SemanticProposal.rejection(
                "uninformative_depth", frame_index, (time.perf_counter() - t0) * 1e3, NAME,
                description="the frame's depth is flat (blank, saturated or wall contact)")
        bi = int(np.argmax(m.posterior))
        name = self.tree.names[bi]
        mine = np.flatnonzero(self._branch == bi)
        best = mine[np.argsort(-m.likelihood[mine])[: s.top_k]]
        w = m.likelihood[best]
        if float(w.sum()) > 0:
            p = float(np.sum(w * self._depth[best]) / float(w.sum()))
        else:  # every entry of the branch pruned: the prior alone chose it
            p = 0.5
        top = int(best[0])
        posterior, depths = self._frame_evidence(m)
        landmarks = self._landmarks(name, self.entry_pose(top, int(m.roll_index[top])))
        ahead = ", ".join(lm.name for lm in landmarks[:3])
        description = f"In {name} at {p:.0%} of its length; " + (
            f"lumens of {ahead} in view." if ahead else "no branch lumen in view.")
        return SemanticProposal(
            branch=name, insertion_depth=p, landmarks=tuple(landmarks),
            description=description, confidence=float(m.posterior[bi]), frame=frame_index,
            latency_ms=(time.perf_counter() - t0) * 1e3, backend=NAME,
            branch_posterior=posterior, branch_insertion_depth=depths)

    def _frame_evidence(self, m: AtlasMatch) -> tuple[dict[str, float], dict[str, float]]:
        """``branch_posterior``: the posterior over branches given the frame alone
        (uniform prior: the normalized branch likelihood), branches at or above
        ``POSTERIOR_FLOOR``; ``branch_insertion_depth``: for each of them the
        likelihood-weighted mean depth of its ``top_k`` best entries."""
        lik = np.bincount(self._branch, weights=m.likelihood, minlength=len(self.tree))
        total = float(lik.sum())
        post = lik / total if total > 0 else np.full(len(lik), 1.0 / len(lik))
        kept = np.flatnonzero(post >= POSTERIOR_FLOOR)
        depth: dict[str, float] = {}
        k = self.settings.top_k
        for i in kept:
            mine = self._entries_of[i]
            best = mine[np.argsort(-m.likelihood[mine])[:k]]
            w = m.likelihood[best]
            depth[self.tree.names[i]] = float(np.sum(w * self._depth[best]) / w.sum()) \
                if float(w.sum()) > 0 else 0.5
        return {self.tree.names[i]: float(post[i]) for i in kept}, depth

    def _landmarks(self, branch: str, pose: Pose) -> list[ProposedLandmark]:
        """Branches visible from ``pose`` other than ``branch`` and its ancestors whose
        lumen would look at least ``min_lumen_px`` wide (as the labels are made)."""
        s = self.settings
        k = self.intrinsics
        exclude = {branch, *self.tree.ancestors(branch)}
        out = []
        for v in self.amap.visible_branches(pose, k, max_distance=s.landmark_max_distance,
                                            exclude=exclude):
            radius = float(self.tree[v.name].radii.min())
            if 2.0 * radius * k.fx / max(v.distance, 1e-6) >= s.min_lumen_px:
                out.append(ProposedLandmark(v.name, v.x, v.y))
        return out


def hop_matrix(tree: CenterlineTree) -> NDArray[np.int64]:
    """(B, B) number of tree edges between every pair of branches (order of
    ``tree.names``); equals ``len(tree.path_between(a, b)) - 1``."""
    names = tree.names
    idx = {n: i for i, n in enumerate(names)}
    b = len(names)
    hops = np.full((b, b), -1, dtype=np.int64)
    neighbours = [[idx[c] for c in tree[n].children]
                  + ([idx[p]] if (p := tree[n].parent) is not None else []) for n in names]
    for start in range(b):
        hops[start, start] = 0
        frontier, d = [start], 0
        while frontier:
            d += 1
            nxt = []
            for i in frontier:
                for j in neighbours[i]:
                    if hops[start, j] < 0:
                        hops[start, j] = d
                        nxt.append(j)
            frontier = nxt
    return hops
