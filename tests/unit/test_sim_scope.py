"""Per-case scope looks (breathvl.sim.scope_variation) and the ``scope`` setting."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from breathvl.airway.io import save_map
from breathvl.airway.landmarks import compute_landmarks
from breathvl.airway.map import AirwayMap
from breathvl.geometry import Intrinsics, Pose
from breathvl.sim import case as case_module
from breathvl.sim.case import CaseSettings, generate_case
from breathvl.sim.labels import label_frame
from breathvl.sim.scope_variation import (
    SCOPES,
    ScopeLook,
    UnknownScope,
    apply_scope_look,
    draw_scope_look,
    fov_mask,
    vignetting,
)

SEEDS = range(400)


def neutral(**changes: Any) -> ScopeLook:
    """A look that changes nothing but what ``changes`` set (JPEG at its best)."""
    base = ScopeLook(seed=0, mask="none", mask_radius=0.6, mask_noise=1.0,
                     vignetting_corner=1.0, vignetting_power=2.0, white_balance=(1.0, 1.0, 1.0),
                     gain=1.0, specular=0.0, shininess=60.0, streaks=0, blobs=0,
                     film_opacity=0.1, contrast=1.0, blur_sigma=0.0, jpeg_quality=95)
    return replace(base, **changes)


def flat(value: int, size: int = 64) -> np.ndarray:
    return np.full((size, size, 3), value, dtype=np.uint8)


def textured(size: int = 64, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(40, 215, (size, size, 3)).astype(np.uint8)


NO_DEPTH = np.zeros((64, 64), dtype=np.float32)


# -- drawing --------------------------------------------------------------------------
def test_drawn_parameters_stay_in_their_documented_ranges_over_many_seeds() -> None:
    looks = [draw_scope_look(s) for s in SEEDS]
    assert {lk.mask for lk in looks} == {"none", "circle", "octagon"}
    for lk in looks:
        assert 0.5 <= lk.mask_radius <= 0.75
        assert 0.5 <= lk.mask_noise <= 2.0
        assert 0.45 <= lk.vignetting_corner <= 0.95
        assert 2.0 <= lk.vignetting_power <= 4.0
        r, g, b = lk.white_balance
        assert 0.85 <= r <= 1.1 and 0.7 <= g <= 1.05 and 0.7 <= b <= 1.35
        assert 0.6 <= lk.gain <= 1.5
        assert 0.0 <= lk.specular <= 0.6 and 30.0 <= lk.shininess <= 120.0
        assert 0 <= lk.streaks <= 3 and 0 <= lk.blobs <= 4
        assert 0.04 <= lk.film_opacity <= 0.25
        assert 0.6 <= lk.contrast <= 1.6
        assert 0.0 <= lk.blur_sigma <= 1.5
        assert 35 <= lk.jpeg_quality <= 95
    # the ranges are covered, not just respected: both ends of gain and JPEG occur
    assert min(lk.gain for lk in looks) < 0.7 and max(lk.gain for lk in looks) > 1.4
    assert min(lk.jpeg_quality for lk in looks) < 40 and max(lk.jpeg_quality for lk in looks) > 90


def test_the_same_seed_draws_the_same_look_and_other_seeds_other_looks() -> None:
    assert draw_scope_look(7) == draw_scope_look(7)
    assert len({draw_scope_look(s) for s in SEEDS}) == len(SEEDS)


# -- the effects ----------------------------------------------------------------------
def test_a_circle_mask_blackens_the_corners_and_a_small_one_the_edges_too() -> None:
    # 64 x 64: half diagonal 45.25 px; an edge midpoint is 0.70, a corner 0.98 of it
    big = apply_scope_look(flat(150), NO_DEPTH, neutral(mask="circle", mask_radius=0.75), 0)
    assert big[:3, :3].max() <= 12 and big[-3:, -3:].max() <= 12
    assert abs(float(big[32, 1].mean()) - 150) < 4  # edge midpoint (r = 0.68) inside
    small = apply_scope_look(flat(150), NO_DEPTH, neutral(mask="circle", mask_radius=0.5), 0)
    assert small[30:34, :3].max() <= 12
    assert abs(float(small[32, 32].mean()) - 150) < 4
    inside = fov_mask(neutral(mask="circle", mask_radius=0.5), 64, 64)
    assert inside.mean() == pytest.approx(np.pi * (0.5 * 45.25) ** 2 / 64 ** 2, abs=0.01)


def test_an_octagon_mask_cuts_the_corners_and_keeps_the_edge_midpoints() -> None:
    out = apply_scope_look(flat(150), NO_DEPTH, neutral(mask="octagon", mask_radius=0.75), 0)
    # corner pixel: (|dx| + |dy|) / sqrt 2 = 0.97 > 0.75, edge midpoint: 0.49
    assert out[:3, :3].max() <= 12 and out[-3:, :3].max() <= 12
    assert abs(float(out[32, 1].mean()) - 150) < 4 and abs(float(out[1, 32].mean()) - 150) < 4


def test_outside_the_mask_is_noisy_black_and_the_noise_changes_per_frame() -> None:
    look = neutral(mask="circle", mask_radius=0.5, mask_noise=2.0, jpeg_quality=95)
    a = apply_scope_look(flat(150), NO_DEPTH, look, 0)
    b = apply_scope_look(flat(150), NO_DEPTH, look, 1)
    outside = ~fov_mask(look, 64, 64)
    assert 0.3 < a[outside].mean() < 4.0
    assert not np.array_equal(a, b)
    assert np.array_equal(a, apply_scope_look(flat(150), NO_DEPTH, look, 0))


def test_vignetting_is_one_at_the_centre_and_the_drawn_factor_at_the_corners() -> None:
    look = neutral(vignetting_corner=0.5, vignetting_power=2.0)
    v = vignetting(look, 64, 64)
    # corner pixel centre at rho = hypot(31.5, 31.5) / 45.25 = 0.984: 1 - 0.5 * 0.969
    assert v[0, 0] == pytest.approx(1 - 0.5 * (np.hypot(31.5, 31.5) / np.hypot(32, 32)) ** 2,
                                    abs=1e-5)
    assert v[31, 31] > 0.999
    out = apply_scope_look(flat(200), NO_DEPTH, look, 0).astype(float)
    assert out[31:33, 31:33].mean() == pytest.approx(200, abs=2)
    assert out[0, 0].mean() == pytest.approx(200 * v[0, 0], abs=4)
    assert out[:4, :4].mean() < out[28:36, 28:36].mean() - 80


def test_white_balance_and_gain_scale_the_channels_and_clip_at_255() -> None:
    out = apply_scope_look(flat(100), NO_DEPTH, neutral(white_balance=(1.1, 0.7, 1.3)), 0)
    assert out[..., 0].mean() == pytest.approx(110, abs=2)
    assert out[..., 1].mean() == pytest.approx(70, abs=2)
    assert out[..., 2].mean() == pytest.approx(130, abs=2)
    bright = apply_scope_look(flat(200), NO_DEPTH, neutral(gain=1.5), 0)
    assert bright.min() >= 253  # 300 clipped


def test_contrast_scales_the_detail_around_the_blurred_image() -> None:
    img = textured()
    lo = apply_scope_look(img, NO_DEPTH, neutral(contrast=0.6), 0).astype(float)
    hi = apply_scope_look(img, NO_DEPTH, neutral(contrast=1.6), 0).astype(float)
    same = apply_scope_look(img, NO_DEPTH, neutral(), 0).astype(float)
    assert lo.std() < 0.75 * same.std() and hi.std() > 1.2 * same.std()


def test_blur_smooths_the_image() -> None:
    img = textured()
    sharp = apply_scope_look(img, NO_DEPTH, neutral(), 0).astype(float)
    soft = apply_scope_look(img, NO_DEPTH, neutral(blur_sigma=1.5), 0).astype(float)
    assert np.abs(np.diff(soft, axis=1)).mean() < 0.5 * np.abs(np.diff(sharp, axis=1)).mean()


def test_jpeg_changes_the_image_and_more_at_a_lower_quality() -> None:
    img = np.repeat(textured()[..., :1], 3, axis=2)  # grey: no chroma subsampling loss
    q95 = apply_scope_look(img, NO_DEPTH, neutral(jpeg_quality=95), 0).astype(float)
    q35 = apply_scope_look(img, NO_DEPTH, neutral(jpeg_quality=35), 0).astype(float)
    assert np.abs(q35 - img).mean() > 1.0
    assert np.abs(q35 - img).mean() > 1.5 * np.abs(q95 - img).mean()


def test_films_brighten_and_specular_adds_highlights_only_where_there_is_a_surface() -> None:
    img = flat(60)
    filmy = apply_scope_look(img, NO_DEPTH, neutral(streaks=3, blobs=4, film_opacity=0.25), 0)
    assert filmy.astype(float).mean() > 60.5 and filmy.max() > 70
    # a plane facing the camera at 10 mm: a highlight; no surface (depth 0): none
    wall = np.full((64, 64), 10.0, dtype=np.float32)
    lit = apply_scope_look(img, wall, neutral(specular=0.6, shininess=30.0), 0)
    assert lit.max() > 150
    unlit = apply_scope_look(img, NO_DEPTH, neutral(specular=0.6, shininess=30.0), 0)
    assert unlit.max() <= 62


def test_a_drawn_look_keeps_shape_and_dtype_and_is_deterministic() -> None:
    img, depth = textured(), np.full((64, 64), 8.0, dtype=np.float32)
    for s in range(6):
        look = draw_scope_look(s)
        a = apply_scope_look(img, depth, look, 3)
        assert a.shape == img.shape and a.dtype == np.uint8
        assert np.array_equal(a, apply_scope_look(img, depth, look, 3))
        assert not np.array_equal(a, img)


# -- labels ---------------------------------------------------------------------------
def test_landmarks_outside_the_field_of_view_are_not_labelled(small_map: AirwayMap) -> None:
    amap = AirwayMap(small_map.mesh, compute_landmarks(small_map), small_map.meta)
    k = Intrinsics(fx=40.64, fy=40.64, cx=32.0, cy=32.0, width=64, height=64)
    pose = Pose.look_at([0.0, 0.0, 10.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0])

    def names(fov: np.ndarray | None) -> set[str]:
        return {lm.name for lm in label_frame(amap, pose, k, 0.0, 0, True, [], fov=fov).landmarks}

    # RMB projects right of the centre (x about 51 px), LMB left (x about 13 px)
    assert names(None) == {"RMB", "LMB"}
    left_half = np.zeros((64, 64), dtype=bool)
    left_half[:, :32] = True
    assert names(left_half) == {"LMB"}
    # both lie at 0.41 half diagonals from the centre: inside r = 0.5, outside r = 0.3
    assert names(fov_mask(neutral(mask="circle", mask_radius=0.5), 64, 64)) == {"RMB", "LMB"}
    assert names(fov_mask(neutral(mask="circle", mask_radius=0.3), 64, 64)) == set()


# -- the scope setting ----------------------------------------------------------------
def test_an_unknown_scope_is_a_value_error_naming_the_choices() -> None:
    with pytest.raises(ValueError, match="renderer, varied.*'fancy'"):
        CaseSettings(scope="fancy")
    with pytest.raises(UnknownScope):
        CaseSettings(scope="Varied")
    assert CaseSettings().scope == "renderer" and CaseSettings(scope="varied").scope == "varied"


def test_the_cli_scope_flag_parses_with_renderer_by_default(
        capsys: pytest.CaptureFixture[str]) -> None:
    from breathvl.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["sim", "case", "--out", "x"]).scope == "renderer"
    assert parser.parse_args(["sim", "case", "--out", "x", "--scope", "varied"]).scope == "varied"
    with pytest.raises(SystemExit):
        parser.parse_args(["sim", "case", "--out", "x", "--scope", "fancy"])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        parser.parse_args(["sim", "case", "--help"])
    assert f"--scope {{{','.join(SCOPES)}}}" in capsys.readouterr().out


@pytest.fixture
def y_map_files(tmp_path: Path, small_map: AirwayMap) -> tuple[Path, Path]:
    d = tmp_path / "ymap"
    save_map(d, small_map)
    return d / "airway.ply", d / "centerline.json"


def _tiny(seed: int, scope: str) -> CaseSettings:
    return CaseSettings(seed=seed, frames=5, width=64, height=64, degradations="default",
                        scope=scope)


def test_the_default_scope_never_applies_a_look_and_writes_none(
        tmp_path: Path, y_map_files: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise AssertionError("apply_scope_look called for scope=renderer")

    monkeypatch.setattr(case_module, "apply_scope_look", refuse)
    generate_case(tmp_path / "c", _tiny(4, "renderer"), *y_map_files)
    info = json.loads((tmp_path / "c" / "case.json").read_text())
    assert "scope_look" not in info and "scope" not in info["settings"]


def test_varied_cases_are_identical_for_one_seed_and_differ_between_seeds(
        tmp_path: Path, y_map_files: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    frames: dict[str, list[np.ndarray]] = {}
    real = case_module.apply_scope_look

    def record(name: str) -> None:
        frames[name] = []

        def wrapped(rgb: np.ndarray, depth: np.ndarray, look: ScopeLook, f: int) -> np.ndarray:
            out = real(rgb, depth, look, f)
            frames[name].append(out)
            return out

        monkeypatch.setattr(case_module, "apply_scope_look", wrapped)

    infos = {}
    for name, seed in (("a", 4), ("b", 4), ("c", 5)):
        record(name)
        generate_case(tmp_path / name, _tiny(seed, "varied"), *y_map_files)
        infos[name] = json.loads((tmp_path / name / "case.json").read_text())
    assert len(frames["a"]) == 5
    assert all(np.array_equal(x, y) for x, y in zip(frames["a"], frames["b"], strict=True))
    assert (tmp_path / "a" / "labels.jsonl").read_text() == \
        (tmp_path / "b" / "labels.jsonl").read_text()
    assert infos["a"]["scope_look"] == infos["b"]["scope_look"]
    assert infos["a"]["scope_look"] != infos["c"]["scope_look"]
    assert infos["a"]["scope_look"]["seed"] == 4 and infos["a"]["settings"]["scope"] == "varied"
    assert "optics" not in json.loads((tmp_path / "a" / "camera.json").read_text())


# -- training -------------------------------------------------------------------------
def test_training_cases_pass_the_scope_and_default_cases_keep_their_marker(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from breathvl.training import cases

    cmds: list[list[str]] = []

    def run(cmd: list[str], what: str) -> None:  # instead of a `breathvl sim case` process
        cmds.append(cmd)
        Path(cmd[cmd.index("--out") + 1]).mkdir()

    monkeypatch.setattr(cases, "_run", run)
    spec = cases.CaseSpec("p", 1, 5, 5.0, "none")
    cases.generate(spec, tmp_path, tmp_path)
    cases.generate(replace(spec, name="q", scope="varied"), tmp_path, tmp_path)
    assert "--scope" not in cmds[0]
    assert cmds[1][cmds[1].index("--scope") + 1] == "varied"
    assert "scope" not in json.loads((tmp_path / "p" / "training-spec.json").read_text())
    assert json.loads((tmp_path / "q" / "training-spec.json").read_text())["scope"] == "varied"
    with pytest.raises(ValueError, match="scope"):
        replace(spec, scope="fancy")


def test_the_pipeline_varies_only_the_cases_it_trains_on() -> None:
    from breathvl.training.cases import default_plan
    from breathvl.training.pipeline import ModelsSettings, scoped_plan

    assert ModelsSettings(plan=default_plan(real=False)).train_scope == "renderer"  # shipped
    cfg = ModelsSettings(plan=default_plan(real=False), train_scope="varied")
    plan = scoped_plan(cfg.plan, cfg.train_scope, cfg.val_every)
    for i, s in enumerate(plan.train):
        is_val = (i + 1) % cfg.val_every == 0  # build_models' validation cases
        assert s.scope == ("renderer" if is_val else "varied"), s.name
    assert all(s.scope == "renderer" for s in plan.eval)
    assert [replace(s, scope="renderer") for s in plan.train] == list(cfg.plan.train)
    assert all(s.scope == "renderer" for s in scoped_plan(cfg.plan, "renderer", 8).train)
    with pytest.raises(ValueError, match="scope"):
        ModelsSettings(train_scope="fancy")


def test_a_mixed_training_scope_alternates_varied_and_renderer_cases() -> None:
    from breathvl.training.cases import default_plan
    from breathvl.training.pipeline import ModelsSettings, scoped_plan

    cfg = ModelsSettings(plan=default_plan(real=False), train_scope="mixed")
    plan = scoped_plan(cfg.plan, cfg.train_scope, cfg.val_every)
    trained = [s for i, s in enumerate(plan.train) if (i + 1) % cfg.val_every != 0]
    assert [s.scope for s in trained[:4]] == ["varied", "renderer", "varied", "renderer"]
    assert abs(sum(s.scope == "varied" for s in trained) * 2 - len(trained)) <= 1
    held = [s for i, s in enumerate(plan.train) if (i + 1) % cfg.val_every == 0]
    assert held and all(s.scope == "renderer" for s in held + list(plan.eval))


def test_models_train_takes_the_training_scope_renderer_by_default() -> None:
    from breathvl.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["models", "train", "--out", "x"]).scope == "renderer"
    assert parser.parse_args(["models", "train", "--out", "x", "--scope", "varied"]
                             ).scope == "varied"
    with pytest.raises(SystemExit):
        parser.parse_args(["models", "train", "--out", "x", "--scope", "fancy"])


def test_the_depth_network_trains_on_scope_looks_and_the_landmark_network_does_not() -> None:
    from breathvl.cli import build_parser
    from breathvl.cli.models import _cmd_models_train
    from breathvl.errors import BreathVLError
    from breathvl.training.pipeline import ModelsSettings

    shipped = ModelsSettings.for_run(real=False)
    assert shipped.depth.scope_looks == 0.5 and shipped.landmarks.scope_looks == 0.0
    assert ModelsSettings.for_run(real=False, depth_scope_looks=0.0).depth.scope_looks == 0.0
    parser = build_parser()
    args = parser.parse_args(["models", "train", "--out", "x"])
    assert args.depth_scope_looks is None  # the settings' own 0.5
    bad = parser.parse_args(["models", "train", "--out", "x", "--depth-scope-looks", "2"])
    with pytest.raises(BreathVLError, match="--depth-scope-looks.*\\[0, 1\\]"):
        _cmd_models_train(bad)
