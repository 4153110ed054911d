"""The training pipeline's math: depth downsampling, losses, heatmap targets,
visibility calibration, ONNX export against torch (torch: the ``train`` extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from breathvl.sim.scope_variation import draw_scope_look, fov_mask
from breathvl.training.dataset import INPUT_SIZE, Samples, downsample_depth, with_scope_looks

torch = pytest.importorskip("torch")

from breathvl.perception.model_card import load_card  # noqa: E402
from breathvl.perception.onnx_models import OnnxDepthEstimator  # noqa: E402
from breathvl.training.export import export_onnx, verify_export, write_card  # noqa: E402
from breathvl.training.nets import DepthHead, UNet, depth_net, landmark_net  # noqa: E402
from breathvl.training.pipeline import calibrate_visibility  # noqa: E402
from breathvl.training.train import (  # noqa: E402
    TrainSettings,
    focal_loss,
    heatmap_targets,
    scale_invariant_loss,
)


def test_downsample_depth_averages_valid_pixels_only() -> None:
    d = np.zeros((4, 4), np.float32)
    d[:2, :2] = [[10, 20], [30, 0]]       # 3 of 4 valid: mean of the valid = 20
    d[:2, 2:] = [[5, 0], [0, 0]]          # 1 of 4 valid: unknown
    d[2:, :] = 8.0
    out = downsample_depth(d, 2)
    assert out[0, 0] == pytest.approx(20.0)
    assert out[0, 1] == 0.0
    assert out[1, 0] == pytest.approx(8.0) and out[1, 1] == pytest.approx(8.0)


def test_scale_invariant_loss_ignores_scale_and_invalid_pixels() -> None:
    gt = torch.tensor([[[1.0, 2.0], [4.0, 0.0]]])          # (1, 2, 2), one invalid
    exact = torch.log(gt.clamp_min(1e-6))[:, None] + 3.0   # right up to a factor e^3
    assert float(scale_invariant_loss(exact, gt)) == pytest.approx(0.0, abs=1e-6)
    wrong = exact.clone()
    wrong[0, 0, 0, 0] += 1.0
    # log ratio d = (1, 0, 0) on the valid pixels: variance 1/3 - 1/9 = 2/9;
    # log-gradient: |Δ| over the valid neighbour pairs (0,0)-(0,1) and (0,0)-(1,0): 2/2
    assert float(scale_invariant_loss(wrong, gt)) == pytest.approx(2 / 9 + 1.0, rel=1e-5)
    assert float(scale_invariant_loss(wrong, torch.zeros_like(gt))) == 0.0


def test_heatmap_targets_peak_at_the_labelled_cell() -> None:
    rows = torch.tensor([[[1.0, 0.30, 0.70], [0.0, 0.5, 0.5]]])  # one labelled, one not
    t = heatmap_targets(rows, 10, sigma=1.0)
    assert t.shape == (1, 2, 10, 10)
    assert float(t[0, 0, 7, 3]) == 1.0                       # u 0.3 -> col 3, v 0.7 -> row 7
    assert float(t[0, 0, 7, 4]) == pytest.approx(np.exp(-0.5))
    assert float(t[0, 1].abs().sum()) == 0.0


def test_focal_loss_is_lower_for_the_right_heatmap() -> None:
    rows = torch.tensor([[[1.0, 0.35, 0.35]]])
    t = heatmap_targets(rows, 8, 1.0)
    good = torch.where(t >= 1.0, torch.tensor(6.0), torch.tensor(-6.0))
    bad = torch.roll(good, shifts=3, dims=-1)
    assert float(focal_loss(good, t)) < 0.01 < float(focal_loss(bad, t))


def test_calibration_finds_the_offset_that_admits_the_true_landmarks() -> None:
    n, k, s = 6, 2, 8
    logits = np.full((n, k, s, s), -8.0, np.float32)
    truth = np.zeros((n, k, 3), np.float32)
    for i in range(n):
        logits[i, 0, 2, 5] = -1.0            # right place, under-confident (sigmoid 0.27)
        truth[i, 0] = (1.0, 5.5 / s, 2.5 / s)
        logits[i, 1, 6, 1] = -3.0            # a false landmark, less confident
    offset, info = calibrate_visibility(logits, truth)
    assert 1.0 <= offset < 3.0               # admits -1 + offset >= 0, not -3 + offset
    assert info["f1_0.1"] == pytest.approx(1.0)
    assert info["f1_0.1_uncalibrated"] == 0.0


def test_unet_shapes() -> None:
    x = torch.zeros(2, 3, INPUT_SIZE, INPUT_SIZE)
    assert depth_net()(x).shape == (2, 1, INPUT_SIZE // 4, INPUT_SIZE // 4)
    assert landmark_net(5)(x).shape == (2, 5, INPUT_SIZE // 4, INPUT_SIZE // 4)
    assert UNet(3, out_stride=8)(x).shape == (2, 3, INPUT_SIZE // 8, INPUT_SIZE // 8)
    with pytest.raises(ValueError):
        UNet(1, out_stride=16)


def test_export_matches_torch_and_loads_as_a_depth_model(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = DepthHead(depth_net()).eval()
    path = tmp_path / "depth.onnx"
    export_onnx(net, path, "depth")
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, INPUT_SIZE, INPUT_SIZE, 3), dtype=np.uint8)
    assert verify_export(net, path, images) < 1e-3
    write_card(path, "depth", "test-depth", "0.0.1", {"name": "depth", "kind": "depth"},
               {"note": "untrained"})
    assert load_card(path, "depth").name == "test-depth"
    est = OnnxDepthEstimator(path)
    d = est.estimate(rng.integers(0, 256, (200, 200, 3), dtype=np.uint8))
    assert d.shape == (200, 200) and d.dtype == np.float32 and (d > 0).all()


def test_models_trained_on_non_shippable_real_data_are_refused_before_any_work(
        tmp_path: Path) -> None:
    from breathvl.errors import BreathVLError
    from breathvl.training.cases import CasePlan, CaseSpec
    from breathvl.training.pipeline import ModelsSettings, build_models

    plan = CasePlan(train=(CaseSpec("real-lidc", 1, 10, 5.0, "none", "lidc-patient1"),),
                    eval=())
    with pytest.raises(BreathVLError, match="CC BY-NC-SA"):
        build_models(tmp_path / "work", tmp_path / "ship", ModelsSettings(plan=plan),
                     progress=False)
    assert not (tmp_path / "work").exists()


def _batch(n: int) -> Samples:
    rng = np.random.default_rng(3)
    s = INPUT_SIZE // 4
    yy, xx = np.mgrid[0:INPUT_SIZE, 0:INPUT_SIZE]
    img = np.stack([140 + 60 * np.sin(xx / 7.0), 80 + 0 * xx, 120 + 40 * np.cos(yy / 9.0)],
                   axis=-1).astype(np.uint8)
    lmk = np.zeros((n, 2, 3), np.float32)
    lmk[:, 0] = (1.0, 0.5, 0.5)     # the centre: inside every field of view
    lmk[:, 1] = (1.0, 0.02, 0.02)   # a corner: outside every mask but "none"
    return Samples(np.repeat(img[None], n, axis=0), rng.uniform(5, 40, (n, s, s)).astype(np.float32),
                   lmk, ("a", "b"), np.zeros(n, np.int32), np.arange(n, dtype=np.int32), ("c",))


def test_scope_looks_change_only_the_drawn_fraction_and_are_reproducible() -> None:
    b = _batch(40)
    assert with_scope_looks(b, np.random.default_rng(0), 0.0) is b
    one = with_scope_looks(b, np.random.default_rng(7), 0.5)
    again = with_scope_looks(b, np.random.default_rng(7), 0.5)
    changed = (one.images != b.images).reshape(len(b), -1).any(axis=1)
    assert 8 <= changed.sum() <= 32                        # about half of 40
    assert np.array_equal(one.images, again.images) and np.array_equal(one.depth, again.depth)
    same = ~changed
    assert np.array_equal(one.depth[same], b.depth[same])
    assert np.array_equal(one.landmarks[same], b.landmarks[same])
    assert np.array_equal(b.images[0], _batch(1).images[0])  # the input left as it was


def test_a_scope_look_blanks_depth_and_landmarks_outside_its_field_of_view() -> None:
    b = _batch(24)
    rng = np.random.default_rng(11)
    out = with_scope_looks(b, np.random.default_rng(11), 1.0)
    rng.random(len(b))
    seeds = rng.integers(0, 2**31 - 1, len(b))                # the looks it drew
    masks = [draw_scope_look(int(s)).mask for s in seeds]
    assert set(masks) - {"none"}                              # some masked looks
    s = b.depth.shape[1]
    for i, seed in enumerate(seeds):
        look = draw_scope_look(int(seed))
        inside = fov_mask(look, INPUT_SIZE, INPUT_SIZE)
        assert out.landmarks[i, 0, 0] == 1.0                  # the centre stays labelled
        assert out.landmarks[i, 1, 0] == (1.0 if look.mask == "none" else 0.0)
        if look.mask == "none":
            assert np.array_equal(out.depth[i], b.depth[i])
            continue
        cells = inside.reshape(s, 4, s, 4).all(axis=(1, 3))
        assert np.array_equal(out.depth[i] > 0, cells)        # known only wholly inside
        assert out.images[i][~inside].mean() < 8              # black outside the mask


def test_the_scope_look_fraction_must_be_a_fraction() -> None:
    with pytest.raises(ValueError, match="scope_looks"):
        TrainSettings(scope_looks=1.5)
    with pytest.raises(ValueError, match="fraction"):
        with_scope_looks(_batch(2), np.random.default_rng(0), -0.1)
