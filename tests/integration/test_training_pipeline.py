"""``breathvl models train`` end to end on a tiny plan: cases, samples, training,
export checked against torch, cards with held-out metrics, shipping, and resuming
(torch: the ``train`` extra, which ``make setup`` installs)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from breathvl.perception.landmarks import OnnxLandmarkDetector  # noqa: E402
from breathvl.perception.model_card import load_card, sha256_of  # noqa: E402
from breathvl.perception.onnx_models import OnnxDepthEstimator  # noqa: E402
from breathvl.training.cases import CasePlan, CaseSpec  # noqa: E402
from breathvl.training.dataset import INPUT_SIZE, Samples  # noqa: E402
from breathvl.training.nets import depth_net  # noqa: E402
from breathvl.training.pipeline import ModelsSettings, build_models  # noqa: E402
from breathvl.training.train import (  # noqa: E402
    TrainSettings,
    depth_loss,
    seed_everything,
    train,
)

pytestmark = pytest.mark.slow

TINY = ModelsSettings(
    plan=CasePlan(train=(CaseSpec("phantom-11", 11, 40, 5.0, "default"),
                         CaseSpec("phantom-12", 12, 40, 5.0, "none")),
                  eval=(CaseSpec("phantom-13", 13, 40, 5.0, "default"),)),
    depth=TrainSettings(epochs=1, batch_size=16, seed=1),
    landmarks=TrainSettings(epochs=1, batch_size=16, seed=2),
    min_name_count=1, val_every=2)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("models")
    summary = build_models(root / "work", root / "ship", TINY, progress=False)
    return root / "work", root / "ship", summary


def test_every_stage_leaves_its_output(built: tuple[Path, Path, dict]) -> None:
    work, ship, summary = built
    for name in ("phantom-11", "phantom-12", "phantom-13"):
        assert (work / "cases" / name / "depth.npz").is_file()
    assert (work / "samples.npz").is_file()
    assert {p.name for p in ship.iterdir()} == {"depth.onnx", "depth.json", "landmarks.onnx",
                                                "landmarks.json"}
    assert json.loads((work / "models.json").read_text())["shipped"] == summary["shipped"]
    assert set(summary["timing_s"]) == {"cases_s", "samples_s", "train_depth_s",
                                        "train_landmarks_s", "export_s", "eval_s"}


def test_shipped_models_load_with_cards_that_carry_held_out_metrics(
        built: tuple[Path, Path, dict]) -> None:
    _, ship, summary = built
    depth_card = load_card(ship / "depth.onnx", "depth")       # sha256 checked
    lmk_card = load_card(ship / "landmarks.onnx", "landmarks")
    assert depth_card.metrics["held_out_cases"] == ["phantom-13"]
    assert set(depth_card.metrics["depth"]) == {"shading", "onnx"}
    assert set(lmk_card.metrics["landmarks"]) == {"lumens", "onnx"}
    assert list(lmk_card.output.names) == summary["landmark_names"]
    assert depth_card.training["export_max_abs_diff"] < 1e-3
    assert depth_card.training["train_cases"][0]["name"] == "phantom-11"
    assert depth_card.input.width == INPUT_SIZE
    frame = np.full((200, 200, 3), 90, np.uint8)
    assert OnnxDepthEstimator(ship / "depth.onnx").estimate(frame).shape == (200, 200)
    found = OnnxLandmarkDetector(ship / "landmarks.onnx").detect(frame)
    assert [d.name for d in found] == summary["landmark_names"]


def test_a_rerun_resumes_from_the_cache_and_gives_the_same_models(
        built: tuple[Path, Path, dict], tmp_path: Path) -> None:
    work, ship, summary = built
    again = build_models(work, tmp_path, TINY, progress=False)
    assert again["timing_s"]["cases_s"] < 5.0       # nothing regenerated
    for name in ("depth.onnx", "landmarks.onnx"):
        assert sha256_of(tmp_path / name) == sha256_of(ship / name)


def _random_samples(n: int, seed: int) -> Samples:
    """``n`` samples of random frames and depths, one unlabelled landmark name."""
    rng = np.random.default_rng(seed)
    s = INPUT_SIZE // 4
    return Samples(rng.integers(0, 256, (n, INPUT_SIZE, INPUT_SIZE, 3), dtype=np.uint8),
                   rng.uniform(1, 30, (n, s, s)).astype(np.float32),
                   np.zeros((n, 1, 3), np.float32), ("Trachea",),
                   np.zeros(n, np.int32), np.arange(n, dtype=np.int32), ("c",))


def _trained_depth(data: Samples, cfg: TrainSettings, ckpt: Path) -> torch.Tensor:
    """The weights, flattened, of a depth network trained from its seeded start."""
    seed_everything(cfg.seed, cfg.threads)
    net = depth_net()
    train(net, "depth", data, depth_loss, cfg, ckpt, progress=False)
    return torch.cat([p.detach().flatten() for p in net.parameters()])


def test_training_is_deterministic_for_a_seed(tmp_path: Path) -> None:
    data = _random_samples(24, 3)
    cfg = TrainSettings(epochs=1, batch_size=8, seed=5)
    weights = []
    for run in ("a", "b"):
        torch.manual_seed(99 if run == "a" else 7)   # whatever the state before
        weights.append(_trained_depth(data, cfg, tmp_path / run))
    assert torch.equal(weights[0], weights[1])
    other = _trained_depth(data, replace(cfg, seed=6), tmp_path / "c")
    assert not torch.equal(weights[0], other)


def test_scope_looks_train_deterministically_on_other_frames(tmp_path: Path) -> None:
    data = _random_samples(16, 4)
    weights = {run: _trained_depth(data, TrainSettings(epochs=1, batch_size=8, seed=5,
                                                       scope_looks=looks), tmp_path / run)
               for run, looks in (("a", 1.0), ("b", 1.0), ("plain", 0.0))}
    assert torch.equal(weights["a"], weights["b"])
    assert not torch.equal(weights["a"], weights["plain"])
