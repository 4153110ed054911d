"""Shared fixtures: a tiny Y-shaped airway (trachea and two main bronchi).

Geometry, mm: the trachea runs along -z from (0, 0, 40) to the carina at the origin,
radius 5; the children run from the carina to (+-15, 0, -20) (length 25), radius 3.5.
The surface is the zero level set of the union of three capsules (min of their signed
distances), extracted by marching cubes at 0.5 mm and oriented outward.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import trimesh
from skimage.measure import marching_cubes

from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import Branch, CenterlineTree
from breathvl.thread_pools import limit_thread_pools

# the test processes track in process as the services and the breathvl command do:
# one BLAS and one OpenCV thread (a float32 product's last bits depend on the BLAS
# thread count, and tests compare the library's proposals with the services' exactly)
limit_thread_pools()

TRACHEA = (np.array([0.0, 0.0, 40.0]), np.array([0.0, 0.0, 0.0]), 5.0)
RIGHT = (np.array([0.0, 0.0, 0.0]), np.array([15.0, 0.0, -20.0]), 3.5)
LEFT = (np.array([0.0, 0.0, 0.0]), np.array([-15.0, 0.0, -20.0]), 3.5)


def capsule_sdf(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


def y_mesh(spacing: float = 0.5) -> trimesh.Trimesh:
    lo = np.array([-25.0, -10.0, -30.0]) + 0.1234  # off-grid: no SDF exactly 0
    hi = np.array([25.0, 10.0, 50.0])
    axes = [np.arange(lo[k], hi[k] + spacing / 2, spacing) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    sdf = np.minimum.reduce([capsule_sdf(grid, *c) for c in (TRACHEA, RIGHT, LEFT)])
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(spacing,) * 3)
    mesh = trimesh.Trimesh(verts + lo, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def segment(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def y_tree() -> CenterlineTree:
    return CenterlineTree([
        Branch("Trachea", None, ("RMB", "LMB"), 0, segment(TRACHEA[0], TRACHEA[1], 41),
               np.full(41, TRACHEA[2])),
        Branch("RMB", "Trachea", (), 1, segment(RIGHT[0], RIGHT[1], 26), np.full(26, RIGHT[2])),
        Branch("LMB", "Trachea", (), 1, segment(LEFT[0], LEFT[1], 26), np.full(26, LEFT[2])),
    ], orientation="LPS")


@pytest.fixture(scope="session")
def _small_mesh() -> trimesh.Trimesh:
    return y_mesh()


@pytest.fixture
def small_mesh(_small_mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A fresh copy of the Y airway surface (tests may damage it)."""
    return _small_mesh.copy()


@pytest.fixture
def small_tree() -> CenterlineTree:
    return y_tree()


@pytest.fixture
def small_map(small_mesh: trimesh.Trimesh, small_tree: CenterlineTree) -> AirwayMap:
    """The Y airway: watertight mesh (outward normals) and its 3-branch tree."""
    return AirwayMap(small_mesh, small_tree, {"source": "tests/conftest.py"})


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A throw-away redis-server on 127.0.0.1 (a free port) for one test module."""
    from tests.stack.processes import RedisServer

    server = RedisServer(tmp_path_factory.mktemp("redis")).start()
    try:
        yield server.url
    finally:
        server.stop()


@pytest.fixture(scope="session")
def tracking_case(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One phantom case for the tracking tests (seed 11, 45 frames, no degradations),
    generated once per test run (~20 s)."""
    from breathvl.sim.case import CaseSettings, generate_case

    out = tmp_path_factory.mktemp("tracking_case")
    generate_case(out, CaseSettings(seed=11, frames=45, degradations="none"))
    return out
