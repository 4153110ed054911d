"""The batched depth renderer against pyrender, and both optimizers on the Y airway."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.registration.cost import CostWeights
from breathvl.registration.depth_render import DepthRenderer
from breathvl.registration.fam import FamCost
from breathvl.registration.optimizer import BatchedPatternSearch, PowellOptimizer

K = Intrinsics(fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)


def _pose(z: float, x: float = 0.0) -> Pose:
    # in the trachea, looking down -z towards the carina, image-up = +y
    return Pose.look_at(np.array([x, 0.0, z]), np.array([0.0, 0.0, -1.0]),
                        np.array([0.0, 1.0, 0.0]))


def test_batched_depth_matches_pyrender_depth(small_map: AirwayMap) -> None:
    from breathvl.errors import RenderingUnavailable

    try:
        from breathvl.sim.render import BronchoscopeRenderer

        gl = BronchoscopeRenderer(small_map.mesh, K, znear=0.05)
    except RenderingUnavailable as e:
        pytest.skip(f"no offscreen OpenGL: {e}")
    poses = [_pose(30.0), _pose(20.0, x=1.5), _pose(10.0)]
    ours = DepthRenderer(small_map, K, width=64, max_depth=500.0).render_poses(poses)
    for pose, z in zip(poses, ours, strict=True):
        _, raster = gl._rasterize(pose)
        hit = raster > 0
        assert hit.mean() > 0.95
        rel = (z[hit] - raster[hit]) / raster[hit]
        # no bias; GL rasterization and ray casting differ by about 1 % (sub-pixel
        # sampling on walls seen at grazing angles)
        assert abs(np.median(rel)) < 0.003
        assert np.median(np.abs(rel)) < 0.02
        assert np.percentile(np.abs(rel), 90) < 0.05
    gl.close()


def test_depth_renderer_batches_equal_single_calls_and_threads(small_map: AirwayMap) -> None:
    poses = [_pose(z) for z in (35.0, 30.0, 25.0, 20.0, 15.0, 10.0)]
    one = np.stack([DepthRenderer(small_map, K, width=16).render_poses([p])[0] for p in poses])
    batch = DepthRenderer(small_map, K, width=16, threads=2).render_poses(poses)
    assert batch.shape == (6, 16, 16)
    np.testing.assert_allclose(batch, one, rtol=1e-6)


@pytest.mark.parametrize("optimizer", [PowellOptimizer(max_evaluations=120),
                                       BatchedPatternSearch(max_evaluations=180)],
                         ids=["powell", "batched"])
def test_optimizers_recover_a_perturbed_pose_from_rendered_depth(
        small_map: AirwayMap, optimizer: PowellOptimizer | BatchedPatternSearch) -> None:
    cost = FamCost(small_map, K, CostWeights(), render_width=24)
    truth = _pose(12.0, x=0.5)
    # the observation: the true depth, at another scale (relative depth)
    observed = 0.1 * DepthRenderer(small_map, K, width=64).render_poses([truth])[0]
    obs = cost.observe(observed)
    start = Pose(truth.rotation, truth.position + np.array([1.5, -1.0, 4.0]))
    result = optimizer.optimize(cost, obs, start)
    before = np.linalg.norm(start.position - truth.position)
    after = np.linalg.norm(result.pose.position - truth.position)
    assert result.evaluations <= optimizer.max_evaluations + 1
    assert result.cost <= result.initial_cost
    assert after < 0.5 * before


def test_rendered_response_matches_an_independent_ray_cast(small_map: AirwayMap) -> None:
    """d^a · cos(incidence)^b · cos(ray)^c against trimesh's own (non-Embree) ray casting."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    from breathvl.perception.base import DepthResponse

    response = DepthResponse(0.8, -0.32, 0.5)
    pose = _pose(20.0, x=1.0)
    r = DepthRenderer(small_map, K, width=8, response=response)
    got = r.render_poses([pose])[0].ravel()
    dirs = r.rays @ pose.rotation.T
    origins = np.broadcast_to(pose.position, dirs.shape)
    locs, ray_idx, tri = RayMeshIntersector(small_map.mesh).intersects_location(
        origins, dirs, multiple_hits=False)
    assert len(ray_idx) == len(dirs)
    order = np.argsort(ray_idx)
    d = np.linalg.norm(locs[order] - origins, axis=1)
    cos_inc = np.abs(np.einsum("ij,ij->i", small_map.mesh.face_normals[tri[order]], dirs))
    want = d ** 0.8 * np.maximum(cos_inc, 0.03) ** -0.32 * r.rays[:, 2] ** 0.5
    np.testing.assert_allclose(got, want, rtol=1e-4)
