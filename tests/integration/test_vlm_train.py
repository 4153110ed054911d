"""``breathvl vlm train`` on a tiny export (two 12-frame phantoms): from scratch (its own
tokenizer, a tiny LLaVA) and with ``--base`` (LoRA on a tiny randomly initialized
checkpoint of the same family, merged), each a checkpoint ``transformers`` loads
without this project's code (the vlm extra: torch, transformers, tokenizers, peft)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="the vlm extra is not installed: pip install -e '.[vlm]'")
pytest.importorskip("transformers", reason="the vlm extra is not installed: pip install -e "
                                           "'.[vlm]'")
pytest.importorskip("peft", reason="the vlm extra is not installed: pip install -e '.[vlm]'")

from breathvl.cli import main  # noqa: E402
from breathvl.sim.case import CaseSettings, generate_case  # noqa: E402
from breathvl.vlm.architecture import TINY, build_model, build_processor  # noqa: E402
from breathvl.vlm.records import read_export  # noqa: E402
from breathvl.vlm.tokenizer import train_tokenizer, wrap_tokenizer  # noqa: E402
from breathvl.vlm.train import (  # noqa: E402
    TRAINING_FILE,
    VlmTrainSettings,
    answer_greedily,
    tokenizer_texts,
    train_vlm,
)

pytestmark = pytest.mark.slow

FILES = {"config.json", "generation_config.json", "model.safetensors", "tokenizer.json",
         "tokenizer_config.json", "processor_config.json", "chat_template.jinja"}


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("vlm")
    cases = []
    for seed in (11, 12):
        out = root / f"phantom-{seed}"
        generate_case(out, CaseSettings(seed=seed, frames=12, degradations="default"),
                      progress=False)
        cases.append(str(out))
    assert main(["vqa", "export", "--cases", *cases, "--out", str(root / "export"),
                 "--test-cases", "phantom-12"]) == 0
    return root / "export"


def _settings(**over: object) -> VlmTrainSettings:
    base = {"steps": 4, "batch_size": 4, "spec": TINY, "log_every": 2, "validate": 2,
            "threads": 1, "warmup": 2, "tokenizer_min_frequency": 2, "vision_steps": 4,
            "vision_batch_size": 4}
    base.update(over)
    return VlmTrainSettings(**base)  # type: ignore[arg-type]


def test_from_scratch_writes_a_checkpoint_transformers_loads_and_answers_with(
        export: Path, tmp_path: Path) -> None:
    from transformers import AutoModelForImageTextToText, AutoProcessor

    out = tmp_path / "model"
    summary = train_vlm([export], out, _settings())
    assert FILES | {TRAINING_FILE} <= {p.name for p in out.iterdir()}
    doc = json.loads((out / TRAINING_FILE).read_text())
    assert doc["samples"] == summary["samples"] == len(read_export(export, "train")) > 0
    assert doc["test_samples"] == len(read_export(export, "test"))
    assert [row["step"] for row in doc["losses"]] == [2, 4]
    assert [row["step"] for row in doc["vision_losses"]] == [2, 4]  # the tower's pretraining
    assert doc["base"] is None and doc["settings"]["spec"]["text_layers"] == TINY.text_layers
    for mode in ("with_motion_context", "without_motion_context"):
        assert 0.0 <= doc["validation"][mode]["parse_rate"] <= 1.0
    config = json.loads((out / "config.json").read_text())
    assert config["architectures"] == ["LlavaForConditionalGeneration"]
    assert config["vision_config"]["model_type"] == "siglip_vision_model"
    assert config["text_config"]["model_type"] == "llama"
    model = AutoModelForImageTextToText.from_pretrained(out, dtype="float32")
    processor = AutoProcessor.from_pretrained(out)
    answer = answer_greedily(model, processor, read_export(export, "test")[0],
                             max_new_tokens=8)
    assert isinstance(answer, str)


def test_base_fine_tunes_a_checkpoint_of_the_family_with_lora_and_merges_it(
        export: Path, tmp_path: Path) -> None:
    import torch
    from safetensors.torch import load_file

    samples = read_export(export, "train")
    tok = wrap_tokenizer(train_tokenizer(tokenizer_texts(samples), vocab_size=600,
                                         min_frequency=2))
    base = tmp_path / "base"
    build_model(tok, TINY, seed=3).save_pretrained(base)  # randomly initialized
    build_processor(tok, TINY).save_pretrained(base)
    out = tmp_path / "tuned"
    summary = train_vlm([export], out, _settings(lr=1e-2, validate=0), base=base)
    assert summary["base"] == str(base) and summary["vision_losses"] == []  # LoRA only
    names = {p.name for p in out.iterdir()}
    assert FILES <= names and "adapter_config.json" not in names  # merged: a plain checkpoint
    before, after = load_file(base / "model.safetensors"), load_file(out / "model.safetensors")
    assert set(before) == set(after)  # the same family and layout, no LoRA tensors left
    # stored as float16: a tensor LoRA left alone is the base's, rounded to float16
    changed = {k for k in before if not torch.equal(before[k].half(), after[k])}
    lora = {k for k in changed if k.endswith(("q_proj.weight", "k_proj.weight", "v_proj.weight",
                                              "o_proj.weight", "fc1.weight", "fc2.weight",
                                              "gate_proj.weight", "up_proj.weight",
                                              "down_proj.weight", "linear_1.weight",
                                              "linear_2.weight", "out_proj.weight"))}
    assert lora and changed == lora, sorted(changed - lora)  # embeddings and norms kept
    assert (out / "tokenizer.json").read_text() == (base / "tokenizer.json").read_text()


def test_base_that_is_no_checkpoint_is_refused_naming_it(export: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    (tmp_path / "empty").mkdir()
    rc = main(["vlm", "train", "--data", str(export), "--out", str(tmp_path / "o"),
               "--base", str(tmp_path / "empty"), "--steps", "1"])
    assert rc == 2
    assert "--base" in capsys.readouterr().err


def test_the_command_trains_a_tiny_model(export: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["vlm", "train", "--data", str(export), "--out", str(out), "--size", "tiny",
                 "--steps", "2", "--batch-size", "2", "--threads", "1", "--validate", "0"]) == 0
    assert f"vlm -> {out}" in capsys.readouterr().out
    assert (out / "model.safetensors").is_file()
