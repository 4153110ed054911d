"""The atlas backend's rendered views, kept outside the process that rendered them.

Rendering an :class:`~breathvl.semantic.atlas.AtlasBackend` (tens of thousands of
views ray-cast through the airway) takes seconds per map and camera; what it
renders, the (N, rings * angles) float32 descriptors, depends only on the map, the
camera, the depth response and the settings in :data:`RENDER_FIELDS`. This module
names those inputs (:func:`atlas_digest`), turns the descriptors into bytes and
back, and builds a backend from them without rendering (:func:`atlas_from_descriptors`:
the same backend, field for field, as one that rendered them).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.semantic.atlas import AtlasBackend, AtlasSettings

FORMAT = 1
"""Bumped whenever the descriptors' computation changes: older entries are not used."""

RENDER_FIELDS = ("spacing", "min_per_branch", "lateral", "lateral_azimuths", "tilt_deg",
                 "tilt_azimuths", "rings", "angles", "max_depth_ratio")
"""The :class:`AtlasSettings` fields the rendered descriptors depend on (the view
poses and the polar grid; ``max_radius_px`` too, named only when set, so that the
atlases cached before it existed keep their names); the others (prior, temperature, thresholds, threads)
only change how a frame is matched, so e.g. ``for_self_context`` shares the views."""


def atlas_digest(intrinsics: Intrinsics, options: dict[str, Any]) -> str | None:
    """A name for the descriptors an atlas of ``options`` (the keyword arguments of
    :class:`AtlasBackend`) renders for ``intrinsics`` (on a given map); None when
    they cannot be named (a depth estimator of the caller's own). The shading
    estimator of ``intrinsics`` is the atlas's own, calibrated vignetting or not (a
    real scope's, :func:`~breathvl.tracking.methods.scope_backend_options`): it
    changes the frame's depth, not what the views render."""
    from breathvl.perception.depth import ShadingDepthEstimator

    est = options.get("depth_estimator")
    if est is not None and not (type(est) is ShadingDepthEstimator
                                and est.intrinsics == intrinsics):
        return None
    settings = options.get("settings") or AtlasSettings()
    s = asdict(settings)
    doc = {"format": FORMAT, "camera": intrinsics.to_dict(),
           "settings": {f: s[f] for f in RENDER_FIELDS}
           | ({} if s["max_radius_px"] is None else {"max_radius_px": s["max_radius_px"]}),
           "undistort_depth": options.get("undistort_depth"),
           "depth_response": None if options.get("depth_response") is None
           else [float(v) for v in options["depth_response"]]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:32]


def descriptors_to_bytes(backend: AtlasBackend) -> bytes:
    """The backend's rendered descriptors: little-endian float32, row-major."""
    return np.ascontiguousarray(backend._desc, dtype="<f4").tobytes()


def descriptors_from_bytes(data: bytes, columns: int) -> NDArray[np.float32]:
    """(N, columns) float32 descriptors; ValueError when the bytes do not fit."""
    if columns <= 0 or len(data) % (4 * columns):
        raise ValueError(f"{len(data)} bytes are not rows of {columns} float32")
    return np.frombuffer(data, dtype="<f4").reshape(-1, columns).astype(np.float32)


class _Precomputed(AtlasBackend):
    """An AtlasBackend whose construction takes its descriptors as given."""

    def __init__(self, amap: AirwayMap, intrinsics: Intrinsics,
                 descriptors: NDArray[np.float32], **options: Any) -> None:
        self._given: NDArray[np.float32] | None = descriptors
        super().__init__(amap, intrinsics, **options)

    def _render(self, rotations: NDArray[np.float64], positions: NDArray[np.float64],
                chunk: int = 2048) -> NDArray[np.float32]:
        given, self._given = self._given, None
        if given is not None and given.shape == (len(rotations), len(self._rays)):
            return given
        return super()._render(rotations, positions, chunk)


def atlas_from_descriptors(amap: AirwayMap, intrinsics: Intrinsics,
                           descriptors: NDArray[np.float32], **options: Any) -> AtlasBackend:
    """The atlas of ``amap`` for ``intrinsics`` with ``descriptors`` rendered earlier
    (by any process, for the same :func:`atlas_digest`); rendered anew when their
    shape does not fit the views."""
    return _Precomputed(amap, intrinsics, descriptors, **options)
