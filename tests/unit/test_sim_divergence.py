"""CT-to-body divergence (breathvl.sim.divergence), the moving mesh it renders through
(breathvl.airway.deformable_raycast, BronchoscopeRenderer.set_vertices) and the
``divergence`` setting of generated cases."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from breathvl.airway.deformable_raycast import DeformableRayCaster
from breathvl.airway.io import read_centerline, save_map
from breathvl.airway.map import AirwayMap
from breathvl.airway.raycast import RayCaster, z_depth_image
from breathvl.airway.tree import CenterlineTree
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import FrameLabel, read_jsonl
from breathvl.io.tum import read_tum
from breathvl.sim import case as case_module
from breathvl.sim.case import CaseSettings, generate_case
from breathvl.sim.divergence import (
    DIVERGENCES,
    MAX_STRAIN,
    BreathingWarp,
    ComposedWarp,
    IdentityWarp,
    StaticWarp,
    UnknownDivergence,
    carry_normals,
    make_warp,
)
from breathvl.sim.phantom import generate_phantom_tree
from breathvl.sim.render import BronchoscopeRenderer, inside_vertex_normals

SEEDS = range(4)


@pytest.fixture(scope="module")
def adult_trees() -> list[CenterlineTree]:
    """Phantom centerline trees (adult size, RAS), no surfaces."""
    return [generate_phantom_tree(s) for s in SEEDS]


def tree_points(tree: CenterlineTree) -> np.ndarray:
    return np.concatenate([b.points for b in tree])


def wall_points(tree: CenterlineTree, rng: np.random.Generator) -> np.ndarray:
    """Points on the lumen wall: each centerline point moved one radius in a random
    direction."""
    pts = tree_points(tree)
    radii = np.concatenate([b.radii for b in tree])
    d = rng.normal(size=pts.shape)
    return pts + radii[:, None] * d / np.linalg.norm(d, axis=1, keepdims=True)


def farthest(tree: CenterlineTree) -> np.ndarray:
    pts = tree_points(tree)
    top = tree[tree.root].points[0]
    return pts[np.argmax(np.linalg.norm(pts - top, axis=1))]


def peak_time(warp: BreathingWarp) -> float:
    """A time at which the breathing cycle is +1."""
    return (0.25 - warp.phase / (2 * np.pi)) * warp.period


# -- the setting ----------------------------------------------------------------------
def test_an_unknown_divergence_is_a_value_error_naming_the_choices() -> None:
    with pytest.raises(ValueError, match="none, breathing, static, both.*'wobbly'"):
        CaseSettings(divergence="wobbly")
    with pytest.raises(UnknownDivergence):
        CaseSettings(divergence="Static")
    with pytest.raises(UnknownDivergence):
        make_warp("wobbly", generate_phantom_tree(0), 0)
    assert CaseSettings().divergence == "none"
    assert CaseSettings(divergence="both").divergence == "both"


def test_the_cli_divergence_flag_parses_with_none_by_default(
        capsys: pytest.CaptureFixture[str]) -> None:
    from breathvl.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["sim", "case", "--out", "x"]).divergence == "none"
    for kind in DIVERGENCES:
        assert parser.parse_args(["sim", "case", "--out", "x", "--divergence", kind]
                                 ).divergence == kind
    with pytest.raises(SystemExit):
        parser.parse_args(["sim", "case", "--out", "x", "--divergence", "wobbly"])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        parser.parse_args(["sim", "case", "--help"])
    assert f"--divergence {{{','.join(DIVERGENCES)}}}" in capsys.readouterr().out


# -- the warps ------------------------------------------------------------------------
def test_none_is_the_identity(adult_trees: list[CenterlineTree]) -> None:
    warp = make_warp("none", adult_trees[0], 3)
    assert isinstance(warp, IdentityWarp) and warp.is_identity and warp.is_static
    pts = tree_points(adult_trees[0])
    assert np.array_equal(warp.displace(pts, 1.7), pts)
    assert np.array_equal(warp.jacobian(pts[:5], 2.0), np.broadcast_to(np.eye(3), (5, 3, 3)))
    pose = Pose.look_at(pts[10], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], roll=0.3)
    assert warp.carry_pose(pose, 5.0) is pose


def test_the_kinds_are_the_documented_classes_and_both_composes_the_other_two(
        adult_trees: list[CenterlineTree]) -> None:
    tree = adult_trees[1]
    static, breathing, both = (make_warp(k, tree, 5) for k in ("static", "breathing", "both"))
    assert isinstance(static, StaticWarp) and static.is_static
    assert isinstance(breathing, BreathingWarp) and not breathing.is_static
    assert isinstance(both, ComposedWarp) and not both.is_static
    pts = wall_points(tree, np.random.default_rng(0))
    for t in (0.0, 0.9, 2.3):
        assert np.allclose(both.displace(pts, t), breathing.displace(static.displace(pts), t),
                           atol=1e-12)
    # the same seed draws the same warp, another seed another
    again = make_warp("static", tree, 5)
    other = make_warp("static", tree, 6)
    assert np.array_equal(again.displace(pts), static.displace(pts))
    assert not np.allclose(other.displace(pts), static.displace(pts))


def test_static_warp_is_zero_at_the_trachea_top_and_a_few_mm_toward_the_periphery(
        adult_trees: list[CenterlineTree]) -> None:
    rng = np.random.default_rng(1)
    for seed, tree in enumerate(adult_trees):
        warp = make_warp("static", tree, seed)
        assert isinstance(warp, StaticWarp)
        top = tree[tree.root].points[0]
        assert np.linalg.norm(warp.displacement(top[None])) == 0.0
        # within 10 mm of the top: at most (10 / extent)^2 of the amplitude (~0.02 mm)
        near = top + rng.uniform(-1, 1, (200, 3)) * 10 / np.sqrt(3)
        assert np.linalg.norm(warp.displacement(near), axis=1).max() < 0.05
        # adult trees are at least as large as the nominal one: the full 3-6 mm
        assert 3.0 <= warp.amplitude <= 6.0
        size = np.linalg.norm(warp.displacement(tree_points(tree)), axis=1)
        assert size.max() == pytest.approx(warp.amplitude, rel=1e-9)
        wall = np.linalg.norm(warp.displacement(wall_points(tree, rng)), axis=1)
        assert wall.max() <= 1.1 * warp.amplitude
        # it grows with the distance from the top: the far half of the tree moves more
        far = np.linalg.norm(tree_points(tree) - top, axis=1) > 0.5 * warp.reach.extent
        assert size[far].mean() > 2 * size[~far].mean()


def test_breathing_is_periodic_zero_mean_mostly_cranio_caudal_and_grows_with_depth(
        adult_trees: list[CenterlineTree]) -> None:
    for seed, tree in enumerate(adult_trees):
        warp = make_warp("breathing", tree, seed)
        assert isinstance(warp, BreathingWarp)
        assert 3.5 <= warp.period <= 4.5 and 5.0 <= warp.amplitude <= 8.0
        e = warp.direction
        assert np.linalg.norm(e) == pytest.approx(1.0)
        # RAS trees: caudal (-z) with some anterior (+y), no left-right
        assert e[0] == 0.0 and e[2] < -0.85 and 0.2 < e[1] < 0.5
        pts = wall_points(tree, np.random.default_rng(seed))
        for t in (0.0, 1.3, 2.9):
            assert np.allclose(warp.displace(pts, t), warp.displace(pts, t + warp.period),
                               atol=1e-9)
            assert np.allclose(warp.displace(pts, t), warp.displace(pts, t + 3 * warp.period),
                               atol=1e-9)
        times = np.arange(64) * warp.period / 64
        mean = np.mean([warp.displacement(pts, t) for t in times], axis=0)
        assert np.abs(mean).max() < 1e-9
        tp = peak_time(warp)
        tip = np.linalg.norm(warp.displacement(farthest(tree)[None], tp))
        assert tip == pytest.approx(warp.amplitude, rel=1e-9)
        carina = np.linalg.norm(warp.displacement(tree[tree.root].points[-1][None], tp))
        assert 0.5 < carina < 2.0
        top = tree[tree.root].points[0]
        assert np.linalg.norm(warp.displacement(top[None], tp)) == 0.0


def test_an_lps_tree_breathes_toward_its_own_anterior(small_map: AirwayMap) -> None:
    warp = make_warp("breathing", small_map.tree, 0)
    assert isinstance(warp, BreathingWarp)
    assert small_map.tree.orientation == "LPS"
    assert warp.direction[1] < -0.2 and warp.direction[2] < -0.85  # LPS anterior is -y
    # a small tree is strained no more than an adult one: the amplitude shrinks with it
    assert warp.amplitude <= 8.0 * warp.reach.extent / 190.0


def _finite_jacobian(warp: object, p: np.ndarray, t: float, h: float = 1e-4) -> np.ndarray:
    cols = []
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = h
        cols.append((warp.displace(p + dp, t) - warp.displace(p - dp, t)) / (2 * h))  # type: ignore[attr-defined]
    return np.stack(cols, axis=-1)


# static: checked when drawn (STATIC_DET, with a little slack for random wall points);
# breathing: 1 +- 3 * 8 mm / 190 mm by construction; both: their product
DET_RANGE = {"static": (0.91, 1.09), "breathing": (0.86, 1.14), "both": (0.8, 1.25)}


@pytest.mark.parametrize("kind", ["static", "breathing", "both"])
def test_the_jacobian_is_the_derivative_and_stays_near_a_rotation(
        adult_trees: list[CenterlineTree], kind: str) -> None:
    rng = np.random.default_rng(2)
    for seed, tree in enumerate(adult_trees):
        warp = make_warp(kind, tree, seed)
        pts = np.concatenate([tree_points(tree), wall_points(tree, rng)])
        for t in (0.0, 0.7, 1.9):
            sample = pts[rng.choice(len(pts), 50, replace=False)]
            assert np.allclose(warp.jacobian(sample, t), _finite_jacobian(warp, sample, t),
                               atol=1e-6)
            j = warp.jacobian(pts, t)
            det = np.linalg.det(j)
            lo, hi = DET_RANGE[kind]
            assert det.min() > lo and det.max() < hi  # no folding, little volume change
            sv = np.linalg.svd(j, compute_uv=False)
            assert np.abs(sv - 1).max() <= MAX_STRAIN + 0.02  # (random wall points)


@pytest.mark.parametrize("kind", ["static", "breathing", "both"])
def test_carry_pose_keeps_an_orthonormal_rotation_and_carrying_back_undoes_it(
        adult_trees: list[CenterlineTree], kind: str) -> None:
    tree = adult_trees[2]
    warp = make_warp(kind, tree, 1)
    rng = np.random.default_rng(3)
    pts = tree_points(tree)
    for i in rng.choice(len(pts), 20, replace=False):
        pose = Pose.look_at(pts[i], rng.normal(size=3), rng.normal(size=3), roll=rng.uniform(-3, 3))
        t = float(rng.uniform(0, 10))
        body = warp.carry_pose(pose, t)
        r = body.rotation
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
        assert np.allclose(body.position, warp.displace(pose.position[None], t)[0])
        back = warp.carry_pose_back(body, t)
        assert np.allclose(back.position, pose.position, atol=1e-8)
        assert np.allclose(back.rotation, pose.rotation, atol=1e-8)


@pytest.mark.parametrize("kind", ["static", "breathing", "both"])
def test_followed_surfaces_move_as_displace_says_and_keep_normals_normal(
        small_mesh: trimesh.Trimesh, small_map: AirwayMap, kind: str) -> None:
    warp = make_warp(kind, small_map.tree, 2)
    v, n = np.asarray(small_mesh.vertices), np.asarray(small_mesh.vertex_normals)
    follow, surface = warp.follow(v), warp.follow_surface(v, n)
    for t in (0.0, 1.1, 2.6):
        vt, nt = surface(t)
        assert np.allclose(follow(t), warp.displace(v, t), atol=1e-12)
        assert np.allclose(vt, warp.displace(v, t), atol=1e-12)
        assert np.allclose(np.linalg.norm(nt, axis=1), 1.0)
        # a tangent of the CT surface, carried by the Jacobian, is a tangent of the body
        tangent = np.cross(n, np.random.default_rng(4).normal(size=n.shape))
        carried = np.einsum("nij,nj->ni", warp.jacobian(v, t), tangent)
        assert np.abs((carried * nt).sum(axis=1)).max() < 1e-9
        assert np.allclose(nt, carry_normals(warp.jacobian(v, t), n), atol=1e-9)


# -- the moving mesh ------------------------------------------------------------------
def _rays(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    origins = np.array([0.0, 0.0, 20.0]) + rng.uniform(-2.0, 2.0, (n, 3))  # in the trachea
    return origins, rng.normal(size=(n, 3))


@pytest.mark.parametrize("backend", ["refit", "rebuild"])
def test_the_deformable_ray_caster_agrees_with_embreex_before_and_after_moves(
        small_mesh: trimesh.Trimesh, backend: str) -> None:
    o, d = _rays(small_mesh, 1001, 0)  # not a multiple of the packet size
    caster = DeformableRayCaster(small_mesh.vertices, small_mesh.faces, backend=backend)
    assert caster.backend == backend
    for step in range(3):
        v = small_mesh.vertices + step * 0.4 * np.sin(small_mesh.vertices / 7.0)
        if step:
            caster.move(v)
        want, want_face = RayCaster(trimesh.Trimesh(v, small_mesh.faces, process=False)).cast(o, d)
        got, got_face = caster.cast(o, d)
        assert np.isfinite(want).all()  # from inside a closed mesh every ray hits
        assert np.allclose(got, want, rtol=0.0, atol=1e-4)
        assert (got_face == want_face).mean() > 0.999  # ties on shared edges may differ
    empty = caster.cast(np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty[0].shape == (0,) and empty[1].shape == (0,)
    outside, face = caster.cast(np.array([[0.0, 0.0, 500.0]]), np.array([[0.0, 0.0, 1.0]]))
    assert np.isinf(outside[0]) and face[0] == -1
    caster.close()
    caster.close()  # twice is harmless


def test_inside_vertex_normals_are_the_normals_trimesh_gives_the_inverted_mesh(
        small_mesh: trimesh.Trimesh) -> None:
    inside = small_mesh.copy()
    inside.invert()
    got = inside_vertex_normals(small_mesh.vertices, inside.faces)
    assert np.allclose(got, inside.vertex_normals, atol=1e-12)


def _k(size: int = 96) -> Intrinsics:
    f = 127.0 * size / 200.0
    return Intrinsics(fx=f, fy=f, cx=size / 2, cy=size / 2, width=size, height=size)


def test_set_vertices_moves_what_the_renderer_sees(small_mesh: trimesh.Trimesh) -> None:
    k = _k()
    pose = Pose.look_at([0.5, -0.5, 30.0], [0.05, 0.0, -1.0], [0.0, 1.0, 0.0])
    with BronchoscopeRenderer(small_mesh, k) as fixed, \
            BronchoscopeRenderer(small_mesh, k, deformable=True) as moving:
        rad, depth = fixed.radiance(pose)
        moving.set_vertices(small_mesh.vertices)  # the same vertices: the same frame
        rad2, depth2 = moving.radiance(pose)
        assert np.allclose(depth2, depth, atol=1e-4) and np.allclose(rad2, rad, atol=1e-5)
        # a rigid shift of the wall by 2 mm along x is the camera shifted by -2 mm
        shift = np.array([2.0, 0.0, 0.0])
        moving.set_vertices(small_mesh.vertices + shift, small_mesh.vertex_normals)
        rad3, depth3 = moving.radiance(pose)
        back = Pose(pose.rotation, pose.position - shift)
        rad4, depth4 = fixed.radiance(back)
        assert np.allclose(depth3, depth4, atol=1e-3)
        assert np.abs(rad3 - rad).mean() > 10 * np.abs(rad3 - rad4).mean()
    with BronchoscopeRenderer(small_mesh, k) as fixed, pytest.raises(RuntimeError):
        fixed.set_vertices(small_mesh.vertices)


# -- generated cases ------------------------------------------------------------------
@pytest.fixture
def y_map_files(tmp_path: Path, small_map: AirwayMap) -> tuple[Path, Path]:
    d = tmp_path / "ymap"
    save_map(d, small_map)
    return d / "airway.ply", d / "centerline.json"


def _settings(divergence: str, **kw: object) -> CaseSettings:
    base: dict[str, object] = {"seed": 3, "frames": 40, "width": 96, "height": 96,
                               "degradations": "default"}
    return CaseSettings(divergence=divergence, **{**base, **kw})  # type: ignore[arg-type]


def _frames(video: Path) -> np.ndarray:
    cap = cv2.VideoCapture(str(video))
    out = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        out.append(frame)
    return np.stack(out).astype(np.float64)


def test_the_default_divergence_renders_the_map_itself_and_writes_nothing_new(
        tmp_path: Path, y_map_files: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[tuple[trimesh.Trimesh, bool]] = []
    real = case_module.BronchoscopeRenderer

    def recording(mesh: trimesh.Trimesh, k: Intrinsics, deformable: bool = False
                  ) -> BronchoscopeRenderer:
        made.append((mesh, deformable))
        return real(mesh, k, deformable=deformable)

    monkeypatch.setattr(case_module, "BronchoscopeRenderer", recording)
    generate_case(tmp_path / "c", CaseSettings(seed=3, frames=4, width=64, height=64),
                  *y_map_files)
    info = json.loads((tmp_path / "c" / "case.json").read_text())
    assert "divergence" not in info and "divergence" not in info["settings"]
    mesh = trimesh.load(y_map_files[0], process=False)
    assert len(made) == 1 and not made[0][1]
    assert np.array_equal(np.asarray(made[0][0].vertices), np.asarray(mesh.vertices))


def test_a_static_case_keeps_the_poses_and_labels_of_none_but_not_its_video(
        tmp_path: Path, y_map_files: tuple[Path, Path]) -> None:
    for kind in ("none", "static"):
        generate_case(tmp_path / kind, _settings(kind), *y_map_files)
    a, b = tmp_path / "none", tmp_path / "static"
    assert (a / "poses_gt.tum").read_text() == (b / "poses_gt.tum").read_text()
    # labels are of the CT pose in the map; only has_gt (is the frame too degraded?)
    # looks at the rendered frame
    la, lb = read_jsonl(a / "labels.jsonl", FrameLabel), read_jsonl(b / "labels.jsonl", FrameLabel)
    both_gt = [(x, y) for x, y in zip(la, lb, strict=True) if x.has_gt and y.has_gt]
    assert len(both_gt) >= 30  # this seed presses on the wall for 7 frames
    assert all(x == y for x, y in both_gt)
    assert (a / "airway.ply").read_bytes() == (b / "airway.ply").read_bytes()  # the CT map
    va, vb = _frames(a / "video.mp4"), _frames(b / "video.mp4")
    assert va.shape == vb.shape == (40, 96, 96, 3)
    assert np.abs(va - vb).mean() > 1.0
    info = json.loads((b / "case.json").read_text())
    div = info["divergence"]
    assert info["settings"]["divergence"] == "static" and div["kind"] == "static"
    warp = make_warp("static", read_centerline(y_map_files[1]), 3)
    assert isinstance(warp, StaticWarp)
    assert div["static"]["amplitude_mm"] == pytest.approx(warp.amplitude, abs=1e-3)
    ts, poses = read_tum(a / "poses_gt.tum")
    per_frame = np.array([np.linalg.norm(warp.displacement(p.position[None])) for p in poses])
    assert np.allclose(div["at_scope"]["per_frame_displacement_mm"], per_frame, atol=1e-3)
    assert div["at_scope"]["displacement_mm"]["max"] == pytest.approx(per_frame.max(), abs=1e-3)


@pytest.mark.parametrize("kind", ["breathing", "both"])
def test_the_rendered_depth_is_the_warped_mesh_seen_from_the_body_pose(
        tmp_path: Path, y_map_files: tuple[Path, Path], kind: str) -> None:
    out = tmp_path / kind
    generate_case(out, _settings(kind, write_depth=True, degradations="none"), *y_map_files)
    ts, poses = read_tum(out / "poses_gt.tum")
    depth = np.load(out / "depth.npz")["depth"].astype(np.float64)
    mesh = trimesh.load(y_map_files[0], process=False)
    tree = read_centerline(y_map_files[1])
    warp = make_warp(kind, tree, 3)
    k = _k()
    rays = k.pixel_rays().reshape(-1, 3)
    ct_caster = RayCaster(mesh)
    centre_gap = []
    for f in range(0, 40, 3):
        t = float(ts[f])
        body = warp.carry_pose(poses[f], t)
        caster = RayCaster(trimesh.Trimesh(warp.displace(mesh.vertices, t), mesh.faces,
                                           process=False))
        want = z_depth_image(caster, body.position, body.rotation, rays, k.width, k.height)
        ct = z_depth_image(ct_caster, poses[f].position, poses[f].rotation, rays, k.width,
                           k.height)
        # depth.npz is float16: 2^-11 relative
        assert np.allclose(depth[f], want, rtol=1e-3, atol=1e-3)
        assert depth[f][48, 48] == pytest.approx(want[48, 48], rel=1e-3)
        centre_gap.append(abs(float(want[48, 48] - ct[48, 48])))
    # the CT seen from the CT pose is another picture: the far walls moved differently
    assert max(centre_gap) > 0.2
