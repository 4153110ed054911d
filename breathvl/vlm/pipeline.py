"""``make vlm``: the phantoms, the export, the training, the measurement, the card.

Stages, each cached under ``out`` (a rerun after an interruption goes on where it
stopped; a stage is redone when what it was made from changed):

1. ``cases/``, ``cases-eval/``: the phantoms of :func:`breathvl.vlm.plan.default_plan`
   (``breathvl sim case``, ``workers`` at a time);
2. ``export/``: ``breathvl vqa export`` of the training phantoms, every labelled
   frame, a few whole cases held out as its test split (:data:`TEST_FRACTION`);
3. ``model/``: ``breathvl vlm train`` from scratch on the export (:mod:`breathvl.vlm.train`);
4. ``eval/vlm/``: the model served by ``breathvl vlm serve`` and measured by
   ``breathvl vqa eval --backend openai`` on the unseen evaluation phantoms, every
   :data:`EVAL_EVERY`-th labelled frame, with and without the motion context;
   ``eval/atlas/``: the atlas on the same frames, side by side;
5. the card, ``model/vlm-card.json`` (:mod:`breathvl.vlm.card`), and with ``ship``
   the model's files copied there (the library's ``breathvl/vlm/model``).

``out/vlm.json`` says what was done and how long each stage took.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from breathvl.errors import BreathVLError
from breathvl.training.cases import generate_all
from breathvl.vlm.card import echo_accuracy, write_card
from breathvl.vlm.engine import CARD_FILE
from breathvl.vlm.plan import VlmPlan, default_plan
from breathvl.vlm.train import TRAINING_FILE, VlmTrainSettings, train_vlm

TEST_FRACTION = 0.0625
"""Share of the training phantoms the export holds out as its test split (3 of 48)."""
EVAL_EVERY = 5
"""Every 5th labelled frame of the evaluation phantoms is measured."""
EVAL_TIMEOUT_S = 30.0
"""The openai backend's deadline per frame in the measurement: generous, so that a
busy machine shows as latency, not as rejected answers."""
MODEL_FILES = ("config.json", "generation_config.json", "model.safetensors",
               "tokenizer.json", "tokenizer_config.json", "processor_config.json",
               "chat_template.jinja", CARD_FILE)
"""What a shipped model folder holds."""
SERVE_TIMEOUT_S = 180.0


@dataclass(frozen=True)
class BuildSettings:
    """What ``make vlm`` does: the cases, the training run, the generation workers."""

    plan: VlmPlan = field(default_factory=default_plan)
    train: VlmTrainSettings = field(default_factory=VlmTrainSettings)
    workers: int = 2

    @classmethod
    def for_run(cls, steps: int | None = None, threads: int | None = None,
                workers: int = 2) -> BuildSettings:
        """The defaults, with the training steps and threads replaced where given."""
        train = VlmTrainSettings()
        if steps is not None:
            train = replace(train, steps=steps)
        if threads is not None:
            train = replace(train, threads=threads)
        return cls(train=train, workers=workers)


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(msg, flush=True)


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _export(case_dirs: list[Path], out: Path) -> Path:
    from breathvl.vqa.export import ExportSettings, export_vqa

    settings = ExportSettings(every=1, test_fraction=TEST_FRACTION, seed=0)
    manifest = out / "manifest.json"
    want = sorted(d.name for d in case_dirs)
    if manifest.is_file():
        doc = json.loads(manifest.read_text())
        have = sorted(c["name"] for c in doc.get("cases", []))
        if have == want and doc.get("every") == 1 and doc.get("split", {}).get(
                "test_fraction") == TEST_FRACTION and all(
                "degradations" in json.loads(line) for line in
                (out / "train.jsonl").read_text().splitlines()[:1]):
            return out
    export_vqa(case_dirs, out, settings)
    return out


def _train(export: Path, out: Path, cfg: VlmTrainSettings, progress: bool) -> dict[str, Any]:
    marker = out / TRAINING_FILE
    want = {**asdict(cfg), "spec": cfg.spec.to_dict()}
    export_digest = file_digest(export / "train.jsonl")
    if marker.is_file() and (out / "model.safetensors").is_file():
        done = json.loads(marker.read_text())
        if done.get("settings") == want and done.get("export_digest") == export_digest:
            return dict(done)
    summary = train_vlm([export], out, cfg, log=lambda m: _log(m, progress))
    summary["export_digest"] = export_digest
    marker.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServedModel:
    """``breathvl vlm serve`` on a model folder, as a child process, for a ``with``
    block: ``base_url`` and ``model`` from its first line."""

    def __init__(self, model_dir: Path, threads: int | None = None,
                 timeout: float = SERVE_TIMEOUT_S, log: Path | None = None) -> None:
        self.model_dir, self.threads, self.timeout, self.log = model_dir, threads, timeout, log
        self.base_url = self.model = ""
        self._proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> ServedModel:
        port = free_port()
        cmd = [sys.executable, "-m", "breathvl.cli", "vlm", "serve", "--model",
               str(self.model_dir), "--port", str(port), "--timeout", str(self.timeout)]
        if self.threads is not None:
            cmd += ["--threads", str(self.threads)]
        err = self.log.open("w") if self.log is not None else subprocess.DEVNULL
        try:
            self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
        finally:
            if self.log is not None and hasattr(err, "close"):
                err.close()
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline().strip()
        parts = line.split()
        if len(parts) != 4 or parts[0] != "serving" or parts[2] != "at":
            self.__exit__(None, None, None)
            raise BreathVLError(f"breathvl vlm serve did not start (first line {line!r}; "
                                f"its log: {self.log})")
        self.model, self.base_url = parts[1], parts[3]
        return self

    def __exit__(self, *_exc: object) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


def _evaluate(model_dir: Path, eval_dirs: list[Path], out: Path, threads: int | None,
              progress: bool) -> dict[str, Any]:
    from breathvl.vqa.semantic_eval import evaluate_backend

    digest = file_digest(model_dir / "model.safetensors")
    cases = [str(d) for d in eval_dirs]
    out.mkdir(parents=True, exist_ok=True)
    reports: dict[str, Any] = {}
    for name in ("vlm", "atlas"):
        d = out / name
        marker = d / "semantic.json"
        if marker.is_file():
            doc = json.loads(marker.read_text())
            if doc.get("cases") == cases and doc.get("every") == EVAL_EVERY and (
                    name == "atlas" or doc.get("model_digest") == digest):
                reports[name] = doc
                continue
        if name == "vlm":
            with ServedModel(model_dir, threads, log=out / "serve.log") as served:
                _log(f"vlm eval: {served.model} at {served.base_url}", progress)
                report = evaluate_backend(
                    eval_dirs, "openai", d, {"base_url": served.base_url,
                                             "model": served.model,
                                             "timeout_s": EVAL_TIMEOUT_S},
                    every=EVAL_EVERY, progress=progress)
            report["model_digest"] = digest
            marker.write_text(json.dumps(report, indent=2) + "\n")
        else:
            report = evaluate_backend(eval_dirs, "atlas", d, every=EVAL_EVERY, progress=progress)
        reports[name] = report
    return reports


def ship_model(model_dir: Path, ship: Path) -> list[str]:
    """Copy the model's files (:data:`MODEL_FILES`) into ``ship``, replacing what a
    previous model left there."""
    ship.mkdir(parents=True, exist_ok=True)
    for old in ship.iterdir():
        if old.is_file() and old.name not in MODEL_FILES and old.name != "README.md":
            old.unlink()
    shipped = []
    for name in MODEL_FILES:
        src = model_dir / name
        if not src.is_file():
            raise BreathVLError(f"{src} is missing; the model folder is incomplete")
        shutil.copyfile(src, ship / name)
        shipped.append(str(ship / name))
    return shipped


def build_vlm(out_dir: str | Path, ship: str | Path | None = None,
              settings: BuildSettings | None = None, progress: bool = False) -> dict[str, Any]:
    """Run every stage of the module docstring; returns what ``out/vlm.json`` holds."""
    cfg = settings or BuildSettings()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}

    t = time.perf_counter()
    done = [0]
    total = len(cfg.plan.train) + len(cfg.plan.eval)

    def on_done(spec: Any) -> None:
        done[0] += 1
        _log(f"cases: {done[0]}/{total} {spec.name}", progress)

    eval_dirs = generate_all(cfg.plan.eval, out / "cases-eval", out / "maps", cfg.workers,
                             on_done)
    train_dirs = generate_all(cfg.plan.train, out / "cases", out / "maps", cfg.workers,
                              on_done)
    timing["cases_s"] = time.perf_counter() - t

    t = time.perf_counter()
    export = _export(train_dirs, out / "export")
    timing["export_s"] = time.perf_counter() - t
    _log(f"export -> {export}", progress)

    t = time.perf_counter()
    model_dir = out / "model"
    training = _train(export, model_dir, cfg.train, progress)
    timing["train_s"] = time.perf_counter() - t

    t = time.perf_counter()
    reports = _evaluate(model_dir, eval_dirs, out / "eval", cfg.train.threads, progress)
    timing["eval_s"] = time.perf_counter() - t

    echo = echo_accuracy(out / "eval" / "vlm" / "predictions.jsonl")
    write_card(model_dir, training, reports["vlm"], reports["atlas"], echo,
               [asdict(s) for s in cfg.plan.train], [asdict(s) for s in cfg.plan.eval],
               {k: round(v, 1) for k, v in timing.items()})
    shipped = ship_model(model_dir, Path(ship)) if ship is not None else []
    summary = {"timing_s": {k: round(v, 1) for k, v in timing.items()},
               "total_s": round(sum(timing.values()), 1),
               "card": json.loads((model_dir / CARD_FILE).read_text()),
               "shipped": shipped}
    (out / "vlm.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
