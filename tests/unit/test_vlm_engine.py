"""``breathvl vlm serve``'s launcher without the engine: the model id, the refusals,
the engine's command, the wait for readiness, and the learning-rate schedule."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from breathvl.vlm.engine import (
    CARD_FILE,
    EngineFailed,
    check_model_dir,
    engine_command,
    model_id,
    shipped_model_dir,
    wait_ready,
)


def _model(tmp_path: Path, name: str = "my model") -> Path:
    d = tmp_path / name
    d.mkdir()
    (d / "config.json").write_text("{}")
    (d / "model.safetensors").write_bytes(b"")
    return d


def test_model_id_is_the_cards_name_and_version_else_the_folder_name(tmp_path: Path) -> None:
    d = _model(tmp_path)
    assert model_id(d) == "my-model"
    (d / CARD_FILE).write_text(json.dumps({"name": "breathvl-vlm", "version": "1.0.0"}))
    assert model_id(d) == "breathvl-vlm-1.0.0"
    (d / CARD_FILE).write_text("not json")
    assert model_id(d) == "my-model"


def test_check_model_dir_names_what_is_missing(tmp_path: Path) -> None:
    with pytest.raises(EngineFailed, match="no such folder"):
        check_model_dir(tmp_path / "nothing")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(EngineFailed, match=r"not a model folder \(no model.safetensors\)"):
        check_model_dir(tmp_path / "half")
    assert check_model_dir(_model(tmp_path, "m")) == (tmp_path / "m").resolve()


def test_shipped_model_dir_is_in_the_package() -> None:
    assert shipped_model_dir() == Path(__file__).resolve().parents[2] / "breathvl" / "vlm" / "model"


def test_engine_command_links_the_model_under_its_id_and_pins_cpu_float32(tmp_path: Path) -> None:
    d = _model(tmp_path, "weights")
    (d / CARD_FILE).write_text(json.dumps({"name": "breathvl-vlm", "version": "2.0"}))
    work = tmp_path / "work"
    work.mkdir()
    cmd = engine_command(d, "0.0.0.0", 8123, work, threads=2, environ={"PATH": "/bin"})
    assert cmd.model_id == "breathvl-vlm-2.0"
    assert (work / "breathvl-vlm-2.0").resolve() == d.resolve()
    assert cmd.cwd == work and cmd.url == "http://0.0.0.0:8123/v1"
    assert cmd.argv[:6] == [sys.executable, "-m", "transformers.cli.transformers", "serve",
                            "breathvl-vlm-2.0", "--device"]
    i = cmd.argv.index("--dtype")
    assert cmd.argv[i + 1] == "float32" and cmd.argv[cmd.argv.index("--port") + 1] == "8123"
    assert cmd.env["HF_HUB_OFFLINE"] == "1" and cmd.env["OMP_NUM_THREADS"] == "2"
    assert cmd.env["PATH"] == "/bin"
    # a second start in the same folder replaces the link
    assert engine_command(d, "::1", 1, work).url == "http://[::1]:1/v1"


def test_wait_ready_returns_once_healthy_and_fails_when_the_engine_exits(tmp_path: Path) -> None:
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        calls: list[str] = []

        def healthy(url: str) -> bool:
            calls.append(url)
            return len(calls) >= 3

        wait_ready(sleeper, "http://h:1/v1", 10.0, healthy)
        assert calls == ["http://h:1/v1"] * 3
        with pytest.raises(EngineFailed, match="did not answer http://h:1/health within"):
            wait_ready(sleeper, "http://h:1/v1", 0.3, lambda _u: False)
    finally:
        sleeper.kill()
        sleeper.wait()
    quitter = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    quitter.wait()
    with pytest.raises(EngineFailed, match="exited with code 3 before it was ready"):
        wait_ready(quitter, "http://h:1/v1", 10.0, lambda _u: False)


def test_learning_rate_warms_up_then_decays_to_a_tenth() -> None:
    pytest.importorskip("numpy")
    from breathvl.vlm.train import VlmTrainSettings, learning_rate

    cfg = VlmTrainSettings(steps=110, warmup=10, lr=1.0)
    assert learning_rate(0, cfg) == pytest.approx(0.1)
    assert learning_rate(9, cfg) == pytest.approx(1.0)
    assert learning_rate(10, cfg) == pytest.approx(1.0)
    assert learning_rate(109, cfg) == pytest.approx(0.1)
    # half way through the decay: 0.1 + 0.9 * 0.5
    assert learning_rate(10 + 99 // 2, cfg) == pytest.approx(0.55, abs=0.02)
