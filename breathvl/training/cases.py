"""The generated cases the perception models are trained and evaluated on.

Training: phantoms (many seeds, every degradation level) and simulated cases through
maps built from real airway data (``../shared/data/real``). Evaluation: other
phantom seeds and other real sources, never seen in training. Every case is written
with its ground-truth depth (``depth.npz``) by ``breathvl sim case --depth``; a case
already on disk with the same settings is reused. A case's ``scope`` is ``renderer``
here; the pipeline (:mod:`breathvl.training.pipeline`) turns the training cases it
trains on to ``varied`` (:mod:`breathvl.sim.scope_variation`).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from breathvl.airway.real_sources import map_build_arguments, real_data_dir
from breathvl.errors import BreathVLError
from breathvl.sim.scope_variation import check_scope

DEGRADATION_CYCLE = ("default", "heavy", "none")


@dataclass(frozen=True)
class CaseSpec:
    """One generated case.

    Attributes:
        name: folder name under the cases directory.
        seed: phantom (when ``source`` is None), trajectory and degradation seed.
        frames, fps: length and frame rate; a low fps spreads the frames over more
            of the airway (the trajectory moves at real speeds in mm/s).
        degradations: ``none``, ``default`` or ``heavy``.
        source: a real source of :func:`map_build_arguments`, None = a phantom.
        scope: ``renderer`` (frames as rendered) or ``varied`` (a per-case scope look,
            ``breathvl sim case --scope varied``).
        depth: write the ground-truth depth maps (``depth.npz``; the perception models
            train on them, the VLM does not need them).
    """

    name: str
    seed: int
    frames: int
    fps: float
    degradations: str
    source: str | None = None
    scope: str = "renderer"
    depth: bool = True

    def __post_init__(self) -> None:
        check_scope(self.scope)


@dataclass(frozen=True)
class CasePlan:
    """The training and evaluation cases (disjoint phantom seeds and real sources)."""

    train: tuple[CaseSpec, ...]
    eval: tuple[CaseSpec, ...]


TRAIN_REAL = ("chaste",)
"""Real sources trained on: those whose licence lets a model trained on them ship
(:func:`breathvl.airway.real_sources.may_ship_derivatives`; fraxinus is MIT too, but
its units are uncertain)."""
EVAL_REAL = ("lidc-patient1", "lidc-patient2", "lidc-patient3", "lidc-patient4",
             "lidc-patient5", "ai-copilot")
"""Real sources evaluated on (testing is what every source's terms allow)."""


def default_plan(train_seeds: range = range(1000, 1036), eval_seeds: range = range(2001, 2005),
                 frames: int = 200, eval_frames: int = 150, fps: float = 5.0,
                 real: bool = True, real_views: int = 3) -> CasePlan:
    """The plan ``make models`` uses.

    Phantom seeds cycle through the degradation levels. ``real``: add cases through
    the maps built from real data, ``real_views`` per TRAIN_REAL source (other seeds,
    other trajectories) for training and one per EVAL_REAL source for the evaluation
    (liquidfun and fraxinus are left out: the first's orientation and the second's
    units are uncertain, so their branch names are not trusted).
    """
    train = [CaseSpec(f"phantom-{s}", s, frames, fps, DEGRADATION_CYCLE[i % 3])
             for i, s in enumerate(train_seeds)]
    evals = [CaseSpec(f"phantom-{s}", s, eval_frames, fps, DEGRADATION_CYCLE[i % 2])
             for i, s in enumerate(eval_seeds)]
    if real:
        train += [CaseSpec(f"real-{r}-{k}", 300 + 10 * i + k, frames, fps,
                           DEGRADATION_CYCLE[k % 3], r)
                  for i, r in enumerate(TRAIN_REAL) for k in range(real_views)]
        evals += [CaseSpec(f"real-{r}", 400 + i, eval_frames, fps, DEGRADATION_CYCLE[i % 2], r)
                  for i, r in enumerate(EVAL_REAL)]
    return CasePlan(tuple(train), tuple(evals))


def _run(cmd: list[str], what: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        tail = (res.stdout + res.stderr).strip().splitlines()[-3:]
        raise BreathVLError(f"{what} failed (exit {res.returncode}): {' | '.join(tail)}")


def _breathvl() -> list[str]:
    return [sys.executable, "-m", "breathvl.cli"]


def real_map(source: str, maps_dir: Path) -> Path:
    """The map folder built from real ``source`` (``breathvl map build``), built once."""
    d = maps_dir / source
    if (d / "airway.ply").is_file() and (d / "centerline.json").is_file():
        return d
    args = map_build_arguments().get(source)
    if args is None:
        raise BreathVLError(f"unknown real source {source!r}; known: "
                            f"{sorted(map_build_arguments())}")
    if not real_data_dir().is_dir():
        raise BreathVLError(f"no real data at {real_data_dir()} (set BREATHVL_REAL_DATA, or "
                            "train on phantoms only with --no-real)")
    _run([*_breathvl(), "map", "build", *args, "--out", str(d)], f"map build of {source}")
    return d


def _marker(spec: CaseSpec) -> str:
    """What ``training-spec.json`` holds: the spec, without the default scope and
    depth (so that cases generated before those settings existed are reused)."""
    d = asdict(spec)
    if d["scope"] == "renderer":
        del d["scope"]
    if d["depth"]:
        del d["depth"]
    return json.dumps(d, sort_keys=True)


def generate(spec: CaseSpec, cases_dir: Path, maps_dir: Path) -> Path:
    """Write (or reuse) the case folder of ``spec``; returns it."""
    out = cases_dir / spec.name
    marker = out / "training-spec.json"
    want = _marker(spec)
    if (marker.is_file() and marker.read_text() == want
            and (not spec.depth or (out / "depth.npz").is_file())):
        return out
    cmd = [*_breathvl(), "sim", "case", "--seed", str(spec.seed), "--frames", str(spec.frames),
           "--fps", str(spec.fps), "--degradations", spec.degradations, "--out", str(out)]
    if spec.depth:
        cmd.append("--depth")
    if spec.scope != "renderer":
        cmd += ["--scope", spec.scope]
    if spec.source is not None:
        m = real_map(spec.source, maps_dir)
        cmd += ["--mesh", str(m / "airway.ply"), "--centerline", str(m / "centerline.json")]
    _run(cmd, f"case {spec.name}")
    marker.write_text(want)
    return out


def generate_all(specs: tuple[CaseSpec, ...], cases_dir: Path, maps_dir: Path,
                 workers: int = 2, on_done: Callable[[CaseSpec], None] | None = None
                 ) -> list[Path]:
    """Generate every case, ``workers`` at a time (each a ``breathvl sim case``
    process); returns the folders in ``specs`` order."""
    cases_dir.mkdir(parents=True, exist_ok=True)
    for s in {s.source for s in specs if s.source is not None}:
        real_map(s, maps_dir)  # once, before the parallel cases need it

    def one(spec: CaseSpec) -> Path:
        p = generate(spec, cases_dir, maps_dir)
        if on_done is not None:
            on_done(spec)
        return p

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        return list(pool.map(one, specs))
