"""The tracking bench's two case sets: a tuning set that settings are chosen on,
and a held-out set that no setting is ever chosen on (issue 26, part 1).

    python bench/case_sets.py --out out/bench [--set NAME|all] [--only CASE,...] [--list]

generates (or reuses) every case of the set under OUT/cases/<case>/. A case through a
real map first builds the map with ``breathvl map build`` into
OUT/maps/<source>/ (the real data is read in place, never copied).

| set | cases | frames | degradations | map |
|---|---|---|---|---|
| tuning | seeds 101-120 | 600 | default | phantom of the seed |
| tuning | seeds 151-155 | 400 | heavy | phantom of the seed |
| tuning | seed 171 | 300 | default | real: ai-copilot |
| held-out | seeds 201-220 | 600 | default | phantom of the seed |
| held-out | seeds 251-255 | 400 | heavy | phantom of the seed |
| held-out | seeds 271-275 | 300 | default | real: LIDC patients 1-5 |
| tuning-divergence | seeds 101-102 | 600 | default | phantom, `--divergence both` |
| held-out-divergence | seeds 201-205 | 600 | default | phantom, `--divergence both` |

The held-out cases share nothing with the tuning cases: other phantoms, other
trajectories, other real airways. Seeds 111-120 joined the tuning set on 2026-12-25:
with 16 cases one case that loses its track or not moved a run's mean by about a
millimetre, more than most changes are worth (docs/navigator.md).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from breathvl.airway.real_sources import map_build_arguments, real_data_dir
from breathvl.sim.case import CaseSettings, generate_case

BIN = Path(sys.executable).parent


@dataclass(frozen=True)
class BenchCase:
    """One case of a set: ``kind`` is ``default``, ``heavy`` or ``real`` (the row group
    of the bench table); ``source`` names the real map (``map_build_arguments``)."""

    name: str
    seed: int
    frames: int
    degradations: str = "default"
    source: str | None = None
    divergence: str = "none"
    same_as: str | None = None

    @property
    def kind(self) -> str:
        if self.divergence != "none":
            return "divergence"
        if self.source is not None:
            return "real"
        return "heavy" if self.degradations == "heavy" else "default"

    def settings(self) -> CaseSettings:
        """The simulator's settings of this case."""
        return CaseSettings(seed=self.seed, frames=self.frames, degradations=self.degradations,
                            divergence=self.divergence)


def _phantoms(seeds: range, frames: int, degradations: str = "default") -> list[BenchCase]:
    prefix = "seed" if degradations == "default" else f"{degradations}"
    return [BenchCase(f"{prefix}-{s}", s, frames, degradations) for s in seeds]


SETS: dict[str, list[BenchCase]] = {
    "tuning": [*_phantoms(range(101, 121), 600), *_phantoms(range(151, 156), 400, "heavy"),
               BenchCase("real-ai-copilot-171", 171, 300, source="ai-copilot")],
    "held-out": [*_phantoms(range(201, 221), 600), *_phantoms(range(251, 256), 400, "heavy"),
                 *[BenchCase(f"real-lidc-patient{i}-{270 + i}", 270 + i, 300,
                             source=f"lidc-patient{i}") for i in range(1, 6)]],
}
SETS["tuning-divergence"] = [
    BenchCase(f"{c.name}-both", c.seed, c.frames, divergence="both", same_as=c.name)
    for c in SETS["tuning"][:2]]
SETS["held-out-divergence"] = [
    BenchCase(f"{c.name}-both", c.seed, c.frames, divergence="both", same_as=c.name)
    for c in SETS["held-out"][:5]]
"""Set name -> its cases. Settings are chosen on ``tuning`` (and
``tuning-divergence``) only. A ``*-divergence`` set renders the first cases of its
set through a body that differs from the map (``--divergence both``); each case's
``same_as`` names the case it is compared with."""


def set_cases(name: str) -> list[BenchCase]:
    """The cases of set ``name`` (a key of :data:`SETS`, or ``all``)."""
    if name == "all":
        return [c for cases in SETS.values() for c in cases]
    if name not in SETS:
        raise SystemExit(f"unknown case set {name!r}: choose from {', '.join(SETS)} or all")
    return SETS[name]


def _real_map(root: Path, source: str) -> Path:
    out = root / "maps" / source
    if (out / "airway.ply").is_file() and (out / "centerline.json").is_file():
        return out
    args = map_build_arguments(real_data_dir())[source]
    res = subprocess.run([str(BIN / "breathvl"), "map", "build", *args, "--out", str(out)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"map build of {source} failed: {(res.stdout + res.stderr)[-400:]}")
    return out


def _matches(out: Path, settings: CaseSettings) -> bool:
    info = out / "case.json"
    if not (info.is_file() and (out / "video.mp4").is_file()):
        return False
    got = json.loads(info.read_text()).get("settings", {})
    got.setdefault("divergence", "none")  # written only when it is not none
    return all(got.get(k) == getattr(settings, k)
               for k in ("seed", "frames", "degradations", "divergence"))


def cached_case(root: Path, case: BenchCase) -> Path:
    """The folder of ``case`` under ROOT/cases/, generated unless a matching one is there."""
    out = root / "cases" / case.name
    settings = case.settings()
    if _matches(out, settings):
        return out
    mesh = centerline = None
    if case.source is not None:
        m = _real_map(root, case.source)
        mesh, centerline = m / "airway.ply", m / "centerline.json"
    t0 = time.perf_counter()
    print(generate_case(out, settings, mesh=mesh, centerline=centerline, progress=False),
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return out


def cached_phantom(cases_root: Path, seed: int, frames: int, degradations: str = "default"
                   ) -> Path:
    """The phantom case CASES_ROOT/seed-<seed> of the other benches (perception,
    stack throughput, model tracking), generated unless a matching one is there."""
    out = cases_root / f"seed-{seed}"
    settings = CaseSettings(seed=seed, frames=frames, degradations=degradations)
    if _matches(out, settings):
        return out
    t0 = time.perf_counter()
    print(generate_case(out, settings, progress=False), f"({time.perf_counter() - t0:.0f} s)",
          flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--set", default="all", help="tuning, held-out or all")
    ap.add_argument("--list", action="store_true", help="print the cases, generate nothing")
    ap.add_argument("--only", default="", help="only these cases of the set (comma-separated)")
    args = ap.parse_args()
    only = {c for c in args.only.split(",") if c}
    for case in set_cases(args.set):
        if only and case.name not in only:
            continue
        if args.list:
            print(case)
        else:
            cached_case(args.out, case)
    return 0


if __name__ == "__main__":
    sys.exit(main())
