"""The tracking methods compared in the paper, as named options.

| name | cost | initial pose of a frame |
|---|---|---|
| ``depth-reg`` | depth term only | previous frame's estimate |
| ``fam`` | full FAM cost | previous frame's estimate |
| ``breath-vl`` | full FAM cost | semantic pose when a fresh proposal passes the consistency check, else previous |
| ``breath-vl-depth`` | depth term only | as ``breath-vl`` |
| ``semantic-only`` | none (no registration) | the semantic pose of the latest valid proposal |
| ``navigator`` | depth term, weak centerline prior, lumen barrier | several hypotheses weighted by a place belief (:mod:`breathvl.tracking.navigator`) |

The first five are the paper's (``breath-vl`` is its method, kept as the paper
describes it); ``navigator`` is the tracker we ship. Each is a
:class:`~breathvl.tracking.strategy.Method` with its strategy: what it does on each
frame, how it registers and which options it takes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from breathvl.errors import BreathVLError
from breathvl.geometry import Intrinsics
from breathvl.io.optics import ScopeOptics
from breathvl.registration.cost import CostWeights
from breathvl.semantic.backend import ATLAS_BACKENDS
from breathvl.tracking.navigator_method import NavigatorStrategy
from breathvl.tracking.paper_methods import RegistrationStrategy, SemanticOnlyStrategy
from breathvl.tracking.strategy import Method

METHODS: dict[str, Method] = {
    "depth-reg": Method("depth-reg", CostWeights.depth_only(), semantic=False,
                        strategy=RegistrationStrategy),
    "fam": Method("fam", CostWeights(), semantic=False, strategy=RegistrationStrategy),
    "breath-vl": Method("breath-vl", CostWeights(), semantic=True,
                        strategy=RegistrationStrategy),
    "breath-vl-depth": Method("breath-vl-depth", CostWeights.depth_only(), semantic=True,
                              strategy=RegistrationStrategy),
    "semantic-only": Method("semantic-only", None, semantic=True,
                            strategy=SemanticOnlyStrategy),
    "navigator": Method("navigator", CostWeights(depth=0.5, landmarks=0.0, centerline=0.05,
                                                 barrier=2.0), semantic=True,
                        strategy=NavigatorStrategy,
                        semantic_interval_s=0.120, semantic_latency_s=0.060),
}

DEFAULT_METHOD = "navigator"
"""The method a session, ``breathvl track``, a QA job and ``make demo`` use when
none is named: the tracker we ship. ``breath-vl`` stays the paper's method."""


def get_method(name: str) -> Method:
    """The method called ``name``; BreathVLError listing the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise BreathVLError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None


def semantic_backend_options(backend: str, self_context: bool,
                             options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The constructor options of the semantic backend ``backend`` for a session:
    ``options`` as given; when the motion context is the backend's own answers
    (``self_context``, :attr:`Method.self_context`) and the backend is the ``atlas``
    (or ``atlas+openai``, for its atlas)
    with no options given, ``AtlasSettings.for_self_context()`` (its milder prior).
    The one place of this rule: ``breathvl track`` and the vlm service use it."""
    out = dict(options or {})
    if self_context and backend == "atlas+openai" and "settings" not in out:
        from breathvl.semantic.atlas import AtlasSettings

        out["settings"] = AtlasSettings.for_self_context()
    if self_context and backend == "atlas" and not out:
        from breathvl.semantic.atlas import AtlasSettings

        out["settings"] = AtlasSettings.for_self_context()
    return out


def scope_backend_options(backend: str, options: Mapping[str, Any], optics: ScopeOptics,
                          camera: Intrinsics, working: Intrinsics) -> dict[str, Any]:
    """``options`` (:func:`semantic_backend_options`) for a real scope's ``optics``,
    defined on frames of ``camera``'s size, when the backend runs on ``working`` (the
    camera at its working resolution): the ``atlas`` (also ``atlas+openai``'s) samples views and frames only
    inside the field of view (``AtlasSettings.max_radius_px``) and reads the frame's
    depth with the calibrated vignetting (unless ``options`` bring an estimator of
    their own). Other backends get ``options`` as they are: they see the cropped
    frame."""
    out = dict(options)
    if backend not in ATLAS_BACKENDS:
        return out
    from breathvl.perception.depth import ShadingDepthEstimator
    from breathvl.semantic.atlas import AtlasSettings

    if optics.fov is not None and optics.fov.kind != "full":
        radius = optics.fov_radius(camera.width, camera.height, (camera.cx, camera.cy))
        if radius <= 0:
            raise BreathVLError("the camera's principal point lies outside the scope's "
                                "field of view (camera.json: K and optics.fov disagree)")
        settings = out.get("settings") or AtlasSettings()
        out["settings"] = replace(settings, max_radius_px=radius * working.width / camera.width)
    if optics.vignetting is not None and out.get("depth_estimator") is None:
        out["depth_estimator"] = ShadingDepthEstimator(
            working, vignetting=optics.vignetting, vignetting_size=(camera.width, camera.height))
    return out
