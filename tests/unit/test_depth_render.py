"""The depth renderer's ray arithmetic, bit for bit that of the code it replaced:
the rotated rays and the incidence term against numpy's einsum, the ray caster's
normalization against np.linalg.norm (the poses of every method depend on these
bits)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.airway.raycast import ray_lengths
from breathvl.geometry import rotate_rays
from breathvl.perception.base import MIN_INCIDENCE_COS, DepthResponse, response_along_rays


@pytest.mark.parametrize("n, m", [(1, 256), (6, 256), (40, 1024), (3, 7)])
def test_rotated_rays_are_the_einsums_bit_for_bit(n, m):
    rng = np.random.default_rng(n * 1000 + m)
    rot = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    rays = rng.normal(size=(m, 3))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    np.testing.assert_array_equal(rotate_rays(rot, rays),
                                  np.einsum("nij,mj->nmi", rot, rays))


def test_the_casters_ray_lengths_are_linalg_norms_bit_for_bit():
    rng = np.random.default_rng(7)
    d = np.einsum("nij,mj->nmi", Rotation.from_rotvec(rng.normal(size=(30, 3))).as_matrix(),
                  rng.normal(size=(500, 3))).reshape(-1, 3)
    np.testing.assert_array_equal(ray_lengths(d), np.linalg.norm(d, axis=1))


def test_the_incidence_term_is_the_einsums_bit_for_bit():
    rng = np.random.default_rng(8)
    normals = rng.normal(size=(500, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dirs = rng.normal(size=(2000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    faces = rng.integers(-1, 500, 2000)
    dist = rng.uniform(1.0, 80.0, 2000)
    ray_cos = rng.uniform(0.5, 1.0, 2000)
    response = DepthResponse(0.8, -0.32, 0.5)
    hit = faces >= 0
    cos = np.ones(2000)
    cos[hit] = np.abs(np.einsum("ij,ij->i", normals[faces[hit]], dirs[hit]))
    expected = dist ** 0.8 * np.maximum(cos, MIN_INCIDENCE_COS) ** -0.32 * ray_cos ** 0.5
    np.testing.assert_array_equal(
        response_along_rays(response, dist, dirs, faces, normals, ray_cos), expected)
