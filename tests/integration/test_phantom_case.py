"""The phantom generator and the case writer: invariants a user relies on.

One phantom (seed 3) and two short cases are generated once for the module; every
check compares against an independent computation (trimesh's own containment and
signed distance, OpenCV's projection, a brute-force nearest-point search).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from breathvl.airway.anatomy import NOMINAL_TREE, SEGMENTAL
from breathvl.airway.io import load_case_map, load_map
from breathvl.io.case import read_case
from breathvl.sim.case import CaseSettings, generate_case
from breathvl.sim.phantom import PhantomSettings, generate_phantom_tree

SEED = 3
FRAMES = 60


@pytest.fixture(scope="module")
def heavy_case(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("case_heavy")
    generate_case(out, CaseSettings(seed=SEED, frames=FRAMES, degradations="heavy",
                                    write_depth=True))
    return out


@pytest.fixture(scope="module")
def clean_case(tmp_path_factory: pytest.TempPathFactory, heavy_case: Path) -> Path:
    """A case rendered through the heavy case's map, as given by --mesh/--centerline."""
    out = tmp_path_factory.mktemp("case_clean")
    generate_case(out, CaseSettings(seed=SEED + 1, frames=30, degradations="none"),
                  mesh=heavy_case / "airway.ply", centerline=heavy_case / "centerline.json")
    return out


def test_case_folder_has_every_file_and_consistent_counts(heavy_case: Path) -> None:
    for name in ("airway.ply", "centerline.json", "camera.json", "video.mp4", "poses_gt.tum",
                 "labels.jsonl", "case.json", "depth.npz"):
        assert (heavy_case / name).is_file(), name
    case = read_case(heavy_case)
    assert len(case.poses_gt) == len(case.labels) == FRAMES
    assert case.intrinsics.width == case.intrinsics.height == 200
    assert case.intrinsics.fx == pytest.approx(127.0)
    np.testing.assert_allclose(case.timestamps, np.arange(FRAMES) / case.fps, atol=1e-6)
    cap = cv2.VideoCapture(str(case.video_path))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (200, 200, 3)
        n += 1
    assert n == FRAMES
    info = json.loads((heavy_case / "case.json").read_text())
    assert info["map"]["seed"] == SEED and info["frames"] == FRAMES
    assert info["frames_with_gt"] == sum(lb.has_gt for lb in case.labels)


def test_phantom_surface_is_watertight_single_and_in_budget(heavy_case: Path) -> None:
    mesh = trimesh.load(heavy_case / "airway.ply", process=True)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # lumen inside, normals out
    assert len(mesh.split(only_watertight=False)) == 1
    assert 50_000 <= len(mesh.faces) <= 150_000
    # adult airway volume is some tens of millilitres
    assert 20_000 < mesh.volume < 150_000


def test_phantom_tree_is_named_to_segmental_level_with_real_proportions(heavy_case: Path) -> None:
    tree = load_map(heavy_case / "airway.ply", heavy_case / "centerline.json").tree
    names = set(tree.names)
    assert {nb.name for nb in NOMINAL_TREE} <= names
    nominal = {nb.name: nb for nb in NOMINAL_TREE}
    for name, nb in nominal.items():
        b = tree[name]
        # +-15 % variation, with a little slack for the bend of the polyline
        assert 0.84 * nb.length <= b.length <= 1.17 * nb.length, name
        assert b.radii[0] <= 1.15 * nb.radius + 1e-9, name
        assert b.parent == nb.parent
    for seg in SEGMENTAL:  # one to two further generations below every segment
        kids = tree.children(seg)
        assert len(kids) == 2 and all(k.startswith(seg + ".") for k in kids)
        depth = max(len(tree.ancestors(d)) - len(tree.ancestors(seg))
                    for d in tree.descendants(seg))
        assert depth in (1, 2)
    rmb, lmb = tree["RMB"], tree["LMB"]
    assert rmb.length < lmb.length and rmb.radii[0] > lmb.radii[0]
    down = np.array([0.0, 0.0, -1.0])

    def angle(b: str) -> float:
        d = tree[b].points[-1] - tree[b].points[0]
        return float(np.degrees(np.arccos(np.dot(d, down) / np.linalg.norm(d))))
    assert angle("RMB") < angle("LMB")  # the right main bronchus is steeper
    assert tree["RMB"].points[-1][0] > 0 > tree["LMB"].points[-1][0]  # RAS: +x is right


def test_phantom_centerline_lies_inside_the_surface(heavy_case: Path) -> None:
    amap = load_map(heavy_case / "airway.ply", heavy_case / "centerline.json")
    pts = np.concatenate([b.points for b in amap.tree])
    assert trimesh.Trimesh(amap.mesh.vertices, amap.mesh.faces).contains(pts).mean() == 1.0


def test_phantom_is_deterministic_per_seed_and_varies_between_seeds() -> None:
    a, b = generate_phantom_tree(11), generate_phantom_tree(11)
    c = generate_phantom_tree(12, PhantomSettings())
    assert a.names == b.names
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.points, y.points)
    assert not np.allclose(a["LMB"].points[-1], c["LMB"].points[-1])


def test_camera_is_inside_the_lumen_on_every_frame(heavy_case: Path, clean_case: Path) -> None:
    for folder in (heavy_case, clean_case):
        case = read_case(folder)
        mesh = trimesh.load(folder / "airway.ply", process=False)
        pos = np.array([p.position for p in case.poses_gt])
        assert mesh.contains(pos).all()
        # trimesh: positive signed distance inside
        clearance = trimesh.proximity.signed_distance(mesh, pos)
        assert clearance.min() > 0.2, clearance.min()


def test_labels_are_consistent_with_poses(heavy_case: Path) -> None:
    case = read_case(heavy_case)
    tree = load_case_map(case).tree
    # brute force over densely resampled centerlines, independent of CenterlineTree.closest
    samples, owners, depth = [], [], []
    for b in tree:
        s = b.arclength
        t = np.linspace(0, s[-1], max(2, int(s[-1] / 0.05)))
        samples.append(np.stack([np.interp(t, s, b.points[:, k]) for k in range(3)], axis=1))
        owners += [b.name] * len(t)
        depth.append(t / s[-1])
    kd = cKDTree(np.concatenate(samples))
    depth_all = np.concatenate(depth)
    labelled = [(lb, p) for lb, p in zip(case.labels, case.poses_gt, strict=True) if lb.has_gt]
    assert labelled, "every frame lost ground truth"
    agree = 0
    for lb, pose in labelled:
        dist, i = kd.query(pose.position)
        # ties at bifurcations may go either way: accept when the label is as near
        label_dist = tree.closest_on_branch(pose.position[None], lb.branch).distance[0]
        assert label_dist <= dist + 0.05
        if owners[i] == lb.branch:
            agree += 1
            assert lb.insertion_depth == pytest.approx(depth_all[i], abs=0.02)
        for lm in lb.landmarks:
            point = tree[lm.name].landmark
            rvec, _ = cv2.Rodrigues(pose.rotation.T)
            tvec = -pose.rotation.T @ pose.position
            uv, _ = cv2.projectPoints(point[None], rvec, tvec, case.intrinsics.K,
                                      np.asarray(case.intrinsics.distortion))
            assert np.allclose(uv.ravel(), [lm.x, lm.y], atol=0.01)
            assert lm.name != lb.branch and lm.name not in tree.ancestors(lb.branch)
    assert agree >= 0.95 * len(labelled)
    assert sum(len(lb.landmarks) for lb, _ in labelled) > 0


def test_degradations_are_labelled_and_severe_frames_lose_ground_truth(heavy_case: Path,
                                                                       clean_case: Path) -> None:
    heavy = read_case(heavy_case)
    kinds = {d for lb in heavy.labels for d in lb.degradations}
    assert "motion_blur" in kinds and len(kinds) >= 2
    for lb in heavy.labels:
        if not lb.has_gt:
            assert lb.branch is None and lb.insertion_depth is None and lb.landmarks == []
            assert lb.degradations, "a frame without ground truth must say why"
    clean = read_case(clean_case)
    assert all(lb.has_gt and not lb.degradations for lb in clean.labels)


def test_ground_truth_depth_matches_ray_casting(heavy_case: Path) -> None:
    case = read_case(heavy_case)
    mesh = trimesh.load(heavy_case / "airway.ply", process=False)
    depth = np.load(heavy_case / "depth.npz")["depth"].astype(np.float64)
    assert depth.shape == (FRAMES, 200, 200)
    k = case.intrinsics
    rays_cam = k.pixel_rays()
    rng = np.random.default_rng(0)
    for f in (0, FRAMES // 2, FRAMES - 1):
        pose = case.poses_gt[f]
        pix = rng.choice(200 * 200, 200, replace=False)
        d_world = rays_cam[pix] @ pose.rotation.T
        loc, ray_idx, _ = mesh.ray.intersects_location(
            np.repeat(pose.position[None], len(pix), 0), d_world, multiple_hits=False)
        z = np.full(len(pix), np.nan)
        z[ray_idx] = (loc - pose.position) @ pose.forward
        rendered = depth[f].ravel()[pix]
        ok = np.isfinite(z) & (rendered > 0)
        assert ok.mean() > 0.95
        rel = np.abs(rendered[ok] - z[ok]) / z[ok]
        # float16 storage: 0.1 %; a pixel on a silhouette edge may see the other surface
        assert np.median(rel) < 0.002
        assert (rel > 0.02).mean() <= 0.02


def test_frames_are_textured_not_uniform(clean_case: Path) -> None:
    cap = cv2.VideoCapture(str(clean_case / "video.mp4"))
    ok, frame = cap.read()
    assert ok
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(float)
    assert gray.std() > 10  # lit near wall, dark lumen ahead
    # mucosa is red: the red channel dominates the lit wall
    b, g, r = (frame[..., i].astype(float).mean() for i in range(3))
    assert r > g and r > b


def test_cli_rejects_mesh_without_centerline(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "breathvl.cli", "sim", "case", "--mesh", "x.ply",
                          "--out", str(tmp_path)], capture_output=True, text=True)
    assert res.returncode == 2
    assert "--mesh and --centerline go together" in res.stderr


def test_cli_reports_a_broken_mesh_by_name(tmp_path: Path) -> None:
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid nothing\nthis is not an stl\n")
    cl = tmp_path / "centerline.json"
    cl.write_text("{}")
    res = subprocess.run([sys.executable, "-m", "breathvl.cli", "sim", "case", "--mesh", str(bad),
                          "--centerline", str(cl), "--out", str(tmp_path / "o")],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert "broken.stl" in res.stderr and "Traceback" not in res.stderr
