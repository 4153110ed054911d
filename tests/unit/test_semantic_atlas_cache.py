"""The atlas's rendered views kept outside the process (breathvl.semantic.atlas_cache)."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics
from breathvl.semantic.atlas import AtlasBackend, AtlasSettings
from breathvl.semantic.atlas_cache import (
    atlas_digest,
    atlas_from_descriptors,
    descriptors_from_bytes,
    descriptors_to_bytes,
)

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)


def _frame() -> np.ndarray:
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[:64, :64]
    dark = np.exp(-((xx - 30) ** 2 + (yy - 34) ** 2) / 120.0)
    red = np.clip(200 - 170 * dark + rng.normal(0, 4, dark.shape), 0, 255)
    return np.stack([red, 0.6 * red, 0.5 * red], axis=-1).astype(np.uint8)


def test_an_atlas_from_stored_descriptors_is_the_rendered_one(small_map: AirwayMap) -> None:
    rendered = AtlasBackend(small_map, K)
    data = descriptors_to_bytes(rendered)
    s = AtlasSettings()
    desc = descriptors_from_bytes(data, s.rings * s.angles)
    cached = atlas_from_descriptors(small_map, K, desc)
    assert cached._desc is desc  # taken as given, not rendered again
    assert cached._desc.tobytes() == rendered._desc.tobytes()
    assert cached._spectra.tobytes() == rendered._spectra.tobytes()
    a = rendered.propose(_frame(), 0, None)
    b = cached.propose(_frame(), 0, None)
    assert (a.branch, a.confidence, a.insertion_depth, a.rejected) == \
        (b.branch, b.confidence, b.insertion_depth, b.rejected)


def test_descriptors_that_do_not_fit_the_views_are_rendered_anew(small_map: AirwayMap) -> None:
    rendered = AtlasBackend(small_map, K)
    cached = atlas_from_descriptors(small_map, K, rendered._desc[:-1].copy())
    assert cached._desc.tobytes() == rendered._desc.tobytes()
    with pytest.raises(ValueError):
        descriptors_from_bytes(b"\0" * 12, 8)


def test_the_digest_names_what_the_render_depends_on() -> None:
    base = atlas_digest(K, {})
    assert base == atlas_digest(K, {"settings": AtlasSettings()})
    # the self-context prior only changes the matching: the same views
    assert base == atlas_digest(K, {"settings": AtlasSettings.for_self_context()})
    assert base != atlas_digest(K, {"settings": AtlasSettings(rings=6)})
    assert base != atlas_digest(Intrinsics(fx=41.0, fy=40.0, cx=32.0, cy=32.0, width=64,
                                           height=64), {})
    assert atlas_digest(K, {"depth_estimator": object()}) is None


def test_a_real_scope_s_shading_estimator_renders_the_same_views_and_its_field_another() -> None:
    from breathvl.io.optics import Vignetting
    from breathvl.perception.depth import ShadingDepthEstimator

    base = atlas_digest(K, {})
    vig = Vignetting(centre=(32.0, 32.0), radii=(0.0, 30.0, 46.0), gain=(1.0, 0.7, 0.5),
                     frames=5)
    calibrated = ShadingDepthEstimator(K, vignetting=vig)
    assert atlas_digest(K, {"depth_estimator": calibrated}) == base
    other = Intrinsics(fx=41.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)
    assert atlas_digest(K, {"depth_estimator": ShadingDepthEstimator(other)}) is None
    narrowed = atlas_digest(K, {"settings": AtlasSettings(max_radius_px=20.0)})
    assert narrowed not in (None, base)
    assert narrowed != atlas_digest(K, {"settings": AtlasSettings(max_radius_px=25.0)})
