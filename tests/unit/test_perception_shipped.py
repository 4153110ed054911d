"""Which depth backend and landmark model are used: configured, shipped, or the
classical fallback (breathvl.perception.shipped)."""

from __future__ import annotations

from pathlib import Path

import pytest

from breathvl.errors import BreathVLError
from breathvl.perception import shipped
from breathvl.perception.shipped import resolve_depth, resolve_landmark_model


@pytest.fixture
def models_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setattr(shipped, "SHIPPED_DIR", tmp_path)
    return tmp_path


def _ship(d: Path, task: str) -> Path:
    (d / f"{task}.onnx").write_bytes(b"x")
    (d / f"{task}.json").write_text("{}")
    return d / f"{task}.onnx"


def test_auto_is_onnx_only_with_a_configured_model_and_shading_otherwise(
        models_dir: Path) -> None:
    assert resolve_depth("auto", None) == ("shading", None)
    assert resolve_depth("auto", "") == ("shading", None)
    assert resolve_depth("auto", "/hospital/depth.onnx") == ("onnx", Path("/hospital/depth.onnx"))
    path = _ship(models_dir, "depth")
    assert resolve_depth("auto", None) == ("shading", None)   # shipped is not the default
    assert resolve_depth("auto", "shipped") == ("onnx", path)
    assert resolve_depth("onnx", None) == ("onnx", path)
    assert resolve_depth("onnx", "shipped") == ("onnx", path)
    assert resolve_depth("shading", None) == ("shading", None)


def test_a_model_without_its_card_is_not_shipped(models_dir: Path) -> None:
    (models_dir / "depth.onnx").write_bytes(b"x")
    assert shipped.shipped_model("depth") is None
    with pytest.raises(BreathVLError, match="no depth model is shipped"):
        resolve_depth("auto", "shipped")


def test_contradictions_are_errors(models_dir: Path) -> None:
    with pytest.raises(BreathVLError, match="needs a model file"):
        resolve_depth("onnx", None)
    with pytest.raises(BreathVLError, match="takes no model file"):
        resolve_depth("shading", "/x.onnx")
    with pytest.raises(BreathVLError, match="unknown depth backend 'midas'"):
        resolve_depth("midas", None)
    with pytest.raises(ValueError, match="unknown perception task"):
        shipped.shipped_model_path("segmentation")


def test_landmark_model_is_off_unless_asked_for(models_dir: Path) -> None:
    assert resolve_landmark_model(None) is None
    assert resolve_landmark_model("") is None
    with pytest.raises(BreathVLError, match="no landmarks model is shipped"):
        resolve_landmark_model("shipped")
    path = _ship(models_dir, "landmarks")
    assert resolve_landmark_model("shipped") == path
    assert resolve_landmark_model("/h/lmk.onnx") == Path("/h/lmk.onnx")


def test_perception_eval_reads_shipped_as_the_shipped_model_too(models_dir: Path) -> None:
    from breathvl.evaluation.perception import resolve_model

    path = _ship(models_dir, "depth")
    assert resolve_model("depth", "shipped", shipped=False) == path
    assert resolve_model("depth", None, shipped=True) == path
    assert resolve_model("depth", None, shipped=False) is None
    assert resolve_model("depth", "/h/d.onnx", shipped=True) == Path("/h/d.onnx")
