"""``make models``: generate the cases, train both networks, export, evaluate, ship.

Stages (each cached under ``out``, so a rerun after an interruption goes on where it
stopped): the cases of the plan (:mod:`breathvl.training.cases`), the samples
(``samples.npz``), the depth and landmark training (checkpoints in ``ckpt/``), the
export (``onnx/depth.onnx``, ``onnx/landmarks.onnx`` with cards, checked against
torch), the evaluation on the held-out cases (``breathvl perception eval`` ->
``eval/perception.json``, whose numbers go into the cards' ``metrics``), and the copy
to ``ship`` (the library's ``breathvl/perception/models``). ``out/models.json``
says what was done and how long each stage took.
"""

from __future__ import annotations

import json
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from breathvl import __version__
from breathvl.airway.real_sources import LICENCES, may_ship_derivatives
from breathvl.errors import BreathVLError
from breathvl.metrics.landmark_metrics import LandmarkCounts, match_landmarks
from breathvl.perception.landmarks import decode_heatmaps
from breathvl.perception.model_card import LandmarkOutputSpec, card_path
from breathvl.sim.scope_variation import UnknownScope
from breathvl.training.cases import CasePlan, CaseSpec, default_plan, generate_all
from breathvl.training.dataset import (
    INPUT_SIZE,
    OUTPUT_STRIDE,
    Samples,
    landmark_vocabulary,
    read_samples,
)
from breathvl.training.export import export_onnx, verify_export, write_card
from breathvl.training.nets import DepthHead, depth_net, landmark_net
from breathvl.training.train import (
    TrainSettings,
    depth_loss,
    make_landmark_loss,
    predict,
    seed_everything,
    train,
)

MODEL_VERSION = "1.0.0"
MAX_MODEL_BYTES = 10 * 1024 * 1024
LANDMARK_OUTPUT = LandmarkOutputSpec(name="heatmaps", format="heatmaps", names=["_"],
                                     visibility="logit", position="soft_argmax", window=2)
VISIBILITY_THRESHOLD = 0.5
"""The tracker's default ``landmark_threshold``; the landmark model's visibility is
calibrated so that this threshold is its best F1@0.1 on the validation cases."""


@dataclass(frozen=True)
class ModelsSettings:
    """What ``make models`` does.

    Attributes:
        plan: training and evaluation cases.
        depth, landmarks: the two training runs. The depth network trains with half
            of its frames given a random scope look on the fly
            (``TrainSettings.scope_looks`` 0.5), so that it holds on real scopes;
            the landmark network on the frames as rendered (trained on scope looks,
            its held-out F1 fell, docs/real-scopes.md).
        min_name_count: a branch name enters the landmark vocabulary when labelled
            at least this often in the training cases.
        val_every: every ``val_every``-th training case (index ``val_every - 1``,
            ...) is held out of the landmark training to calibrate its visibility.
        workers: cases generated at a time.
        train_scope: ``scope`` of the training cases the networks learn from
            (``renderer``, the default and the shipped models: as rendered;
            ``varied``: each with its own scope look, for real bronchoscopes: on the
            SDU frames its depth agrees with shading and darkness on 30 of 30 frames
            against 7 of 30, but on rendered cases it tracks worse, docs/real-scopes.md;
            ``mixed``: ``varied`` and ``renderer`` in turn, also 30 of 30, and less
            worse on rendered cases, :func:`scoped_plan`).
            The landmark validation cases and the held-out evaluation cases keep their
            own (the plan's ``renderer``).
    """

    plan: CasePlan = field(default_factory=default_plan)
    depth: TrainSettings = field(
        default_factory=lambda: TrainSettings(epochs=16, seed=1, scope_looks=0.5))
    landmarks: TrainSettings = field(default_factory=lambda: TrainSettings(epochs=24, seed=2))
    min_name_count: int = 20
    val_every: int = 8
    workers: int = 2
    train_scope: str = "renderer"

    def __post_init__(self) -> None:
        check_train_scope(self.train_scope)

    @classmethod
    def for_run(cls, real: bool = True, depth_epochs: int | None = None,
                landmark_epochs: int | None = None, train_scope: str = "renderer",
                depth_scope_looks: float | None = None) -> ModelsSettings:
        """The defaults on :func:`default_plan` (``real``: with the real airway
        data), each run's epochs and the depth run's ``scope_looks`` replaced where
        given (``breathvl models train``). ValueError for a fraction outside [0, 1]."""
        cfg = cls(plan=default_plan(real=real), train_scope=train_scope)
        if depth_scope_looks is not None:
            cfg = replace(cfg, depth=replace(cfg.depth, scope_looks=depth_scope_looks))
        if depth_epochs is not None:
            cfg = replace(cfg, depth=replace(cfg.depth, epochs=depth_epochs))
        if landmark_epochs is not None:
            cfg = replace(cfg, landmarks=replace(cfg.landmarks, epochs=landmark_epochs))
        return cfg


TRAIN_SCOPES = ("renderer", "varied", "mixed")
"""The values of ``ModelsSettings.train_scope``: a case ``scope`` (:data:`SCOPES`)
for every training case, or ``mixed``: ``varied`` and ``renderer`` in turn."""


def check_train_scope(train_scope: str) -> str:
    """``train_scope`` if it is one of :data:`TRAIN_SCOPES`; raises UnknownScope."""
    if train_scope not in TRAIN_SCOPES:
        raise UnknownScope(f"train scope must be one of {', '.join(TRAIN_SCOPES)}, got "
                           f"{train_scope!r}")
    return train_scope


def scoped_plan(plan: CasePlan, train_scope: str, val_every: int) -> CasePlan:
    """``plan`` with ``train_scope`` on the training cases trained on; the validation
    cases (every ``val_every``-th training case, as in :func:`build_models`) and the
    evaluation cases are left as they are. ``mixed`` gives the trained-on cases
    ``varied`` and ``renderer`` in turn, starting with ``varied``."""
    check_train_scope(train_scope)
    train: list[CaseSpec] = []
    k = 0  # trained-on cases so far
    for i, s in enumerate(plan.train):
        if (i + 1) % val_every == 0:
            train.append(s)
            continue
        scope = train_scope if train_scope != "mixed" else ("varied", "renderer")[k % 2]
        train.append(replace(s, scope=scope))
        k += 1
    return CasePlan(tuple(train), plan.eval)


def _log(msg: str, progress: bool) -> None:
    if progress:
        print(msg, flush=True)


def calibrate_visibility(logits: NDArray[np.float32], truth: NDArray[np.float32],
                         offsets: NDArray[np.float64] | None = None
                         ) -> tuple[float, dict[str, float]]:
    """The logit offset that maximizes F1@0.1 at VISIBILITY_THRESHOLD.

    Args:
        logits: (N, K, h, w) heatmap logits of the validation frames.
        truth: (N, K, 3) rows (labelled, u, v), u, v normalized.
        offsets: candidates (default -4 ... 4 by 0.25).
    Returns:
        (offset, {"f1_0.1": best F1, "f1_0.1_uncalibrated": F1 at offset 0}).
    """
    spec = LANDMARK_OUTPUT.model_copy(update={"names": [f"n{k}" for k in range(logits.shape[1])]})
    rows = [decode_heatmaps(m, spec) for m in logits]  # visibility = sigmoid(peak)
    peaks = logits.reshape(logits.shape[0], logits.shape[1], -1).max(axis=2).astype(np.float64)
    gts = [[(str(k), float(t[1]), float(t[2])) for k, t in enumerate(fr) if t[0] > 0.5]
           for fr in truth]
    cand = np.arange(-4.0, 4.01, 0.25) if offsets is None else offsets
    best, best_f1, f1_at_0 = 0.0, -1.0, 0.0
    for b in cand:
        counts = LandmarkCounts()
        for r, pk, gt in zip(rows, peaks, gts, strict=True):
            keep = 1.0 / (1.0 + np.exp(-(pk + b))) >= VISIBILITY_THRESHOLD
            pred = [(str(k), float(r[k, 1]), float(r[k, 2])) for k in np.flatnonzero(keep)]
            counts = counts + match_landmarks(gt, pred, 0.1)
        if abs(b) < 1e-9:
            f1_at_0 = counts.f1
        if counts.f1 > best_f1 + 1e-12:
            best, best_f1 = float(b), counts.f1
    return best, {"f1_0.1": best_f1, "f1_0.1_uncalibrated": f1_at_0}


def _samples(out: Path, train_dirs: list[Path], names: tuple[str, ...],
             scopes: list[str]) -> Samples:
    path = out / "samples.npz"
    key = out / "samples.json"
    what: dict[str, Any] = {"cases": [d.name for d in train_dirs], "names": names,
                            "input": INPUT_SIZE, "stride": OUTPUT_STRIDE}
    if any(s != "renderer" for s in scopes):  # same folder names, other frames
        what["scopes"] = scopes
    want = json.dumps(what)
    if path.is_file() and key.is_file() and key.read_text() == want:
        return Samples.load(path)
    s = read_samples(train_dirs, names)
    s.save(path)
    key.write_text(want)
    return s


def build_models(out: str | Path, ship: str | Path | None = None,
                 settings: ModelsSettings | None = None, progress: bool = True) -> dict[str, Any]:
    """Train, export, evaluate and (with ``ship``) ship both models; returns the
    summary also written to ``out/models.json``.

    Raises BreathVLError when shipping models trained on a real source whose licence
    does not allow it (:func:`breathvl.airway.real_sources.may_ship_derivatives`),
    when a model is over 10 MB or when its export does not match torch.
    """
    cfg = settings or ModelsSettings()
    cfg = replace(cfg, plan=scoped_plan(cfg.plan, cfg.train_scope, cfg.val_every))
    sources = {s.source for s in cfg.plan.train if s.source is not None}
    if ship is not None and not all(may_ship_derivatives(s) for s in sources):
        raise BreathVLError(
            "not shipping models trained on real data whose licence does not allow it "
            f"({', '.join(f'{s}: {LICENCES.get(s)}' for s in sorted(sources))}); train on "
            "phantoms and permissively licensed sources only (SOURCES.md)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}
    t = time.perf_counter()
    specs = cfg.plan.train + cfg.plan.eval
    done = [0]

    def on_done(spec: Any) -> None:
        done[0] += 1
        _log(f"cases: {done[0]}/{len(specs)} {spec.name}", progress)

    dirs = generate_all(specs, out / "cases", out / "real-maps", cfg.workers, on_done)
    train_dirs, eval_dirs = dirs[:len(cfg.plan.train)], dirs[len(cfg.plan.train):]
    timing["cases_s"] = time.perf_counter() - t

    t = time.perf_counter()
    names = landmark_vocabulary(train_dirs, cfg.min_name_count)
    if not names:
        raise BreathVLError(f"no branch name is labelled {cfg.min_name_count} times in the "
                            "training cases; generate more frames")
    data = _samples(out, train_dirs, names, [s.scope for s in cfg.plan.train])
    val_cases = np.arange(len(train_dirs))[cfg.val_every - 1::cfg.val_every]
    is_val = np.isin(data.case, val_cases)
    timing["samples_s"] = time.perf_counter() - t
    _log(f"samples: {len(data)} frames ({int(is_val.sum())} validation), "
         f"{len(names)} landmark names", progress)

    t = time.perf_counter()
    seed_everything(cfg.depth.seed, cfg.depth.threads)  # the initial weights too
    dnet = depth_net()
    dlog = train(dnet, "depth", data, depth_loss, cfg.depth, out / "ckpt", progress)
    timing["train_depth_s"] = time.perf_counter() - t

    t = time.perf_counter()
    seed_everything(cfg.landmarks.seed, cfg.landmarks.threads)
    lnet = landmark_net(len(names))
    train_idx = np.flatnonzero(~is_val)
    llog = train(lnet, "landmarks", data.subset(train_idx), make_landmark_loss(cfg.landmarks),
                 cfg.landmarks, out / "ckpt", progress)
    val_idx = np.flatnonzero(is_val)
    offset, calib = 0.0, dict[str, float]()
    if len(val_idx):
        offset, calib = calibrate_visibility(predict(lnet, data.images[val_idx]),
                                             data.landmarks[val_idx])
        assert lnet.head.bias is not None
        with torch.no_grad():
            lnet.head.bias.add_(offset)
    timing["train_landmarks_s"] = time.perf_counter() - t
    _log(f"landmarks: visibility offset {offset:+.2f} -> validation F1@0.1 "
         f"{calib.get('f1_0.1', float('nan')):.3f}", progress)

    t = time.perf_counter()
    onnx_dir = out / "onnx"
    dpath, lpath = onnx_dir / "depth.onnx", onnx_dir / "landmarks.onnx"
    check = data.images[np.linspace(0, len(data) - 1, 8).astype(int)]
    export_onnx(DepthHead(dnet), dpath, "depth")
    ddiff = verify_export(DepthHead(dnet), dpath, check)
    export_onnx(lnet, lpath, "heatmaps")
    ldiff = verify_export(lnet, lpath, check)
    for p in (dpath, lpath):
        if p.stat().st_size > MAX_MODEL_BYTES:
            raise BreathVLError(f"{p} is {p.stat().st_size / 2**20:.1f} MB, over the 10 MB "
                                "that may be shipped; reduce the network")
    data_info = {
        "generator": f"breathvl {__version__}",
        "train_cases": [asdict(s) for s in cfg.plan.train],
        "eval_cases": [asdict(s) for s in cfg.plan.eval],
        "train_scope": cfg.train_scope,
        "real_sources": {s: LICENCES.get(s) for s in sorted(sources)},
        "samples": len(data), "validation_samples": int(is_val.sum()),
        "torch": torch.__version__, "python": platform.python_version(),
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads",
    }
    dtrain = {**data_info, "settings": asdict(cfg.depth), "log": dlog,
              "loss": "scale-invariant log loss (λ = 1) + log-gradient L1",
              "export_max_abs_diff": ddiff}
    ltrain = {**data_info, "settings": asdict(cfg.landmarks), "log": llog,
              "loss": "CenterNet focal loss on Gaussian heatmaps",
              "visibility_offset": offset, "validation": calib,
              "export_max_abs_diff": ldiff}
    lout = LANDMARK_OUTPUT.model_copy(update={"names": list(names)}).model_dump()
    dout = {"name": "depth", "kind": "depth"}
    write_card(dpath, "depth", "breathvl-depth-unet96", MODEL_VERSION, dout, dtrain)
    write_card(lpath, "landmarks", "breathvl-landmarks-unet96", MODEL_VERSION, lout, ltrain)
    timing["export_s"] = time.perf_counter() - t

    t = time.perf_counter()
    eval_out = out / "eval"
    cmd = [sys.executable, "-m", "breathvl.cli", "perception", "eval", "--cases",
           *map(str, eval_dirs), "--depth-model", str(dpath), "--landmark-model", str(lpath),
           "--no-shipped", "--out", str(eval_out)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise BreathVLError(f"perception eval failed: {(res.stdout + res.stderr)[-500:]}")
    metrics = json.loads((eval_out / "perception.json").read_text())
    held_out = [d.name for d in eval_dirs]
    dmetrics = {"held_out_cases": held_out, "depth": metrics["depth"],
                "latency_ms": {k: v for k, v in metrics["latency_ms"].items()
                               if k.startswith("depth/")}}
    lmetrics = {"held_out_cases": held_out, "landmarks": metrics["landmarks"],
                "latency_ms": {k: v for k, v in metrics["latency_ms"].items()
                               if k.startswith("landmarks/")}}
    write_card(dpath, "depth", "breathvl-depth-unet96", MODEL_VERSION, dout, dtrain, dmetrics)
    write_card(lpath, "landmarks", "breathvl-landmarks-unet96", MODEL_VERSION, lout, ltrain,
               lmetrics)
    timing["eval_s"] = time.perf_counter() - t
    _log(res.stdout.strip(), progress)

    shipped: list[str] = []
    if ship is not None:
        sd = Path(ship)
        sd.mkdir(parents=True, exist_ok=True)
        for p in (dpath, lpath):
            for f in (p, card_path(p)):
                shutil.copyfile(f, sd / f.name)
                shipped.append(str(sd / f.name))
    summary = {"timing_s": {k: round(v, 1) for k, v in timing.items()},
               "total_s": round(sum(timing.values()), 1),
               "models": {p.name: {"bytes": p.stat().st_size} for p in (dpath, lpath)},
               "landmark_names": list(names), "visibility_offset": offset,
               "calibration": calib, "evaluation": metrics, "shipped": shipped}
    (out / "models.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
