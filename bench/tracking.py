"""The tracking benchmark of the engine issue: five phantom cases (seeds 101-105,
900 frames, default degradations), generated once and cached, then every method.

    python bench/tracking.py --out out/bench [--seeds 101,102] [--frames 900]

Writes OUT/cases/seed-<S>/ (reused when its case.json matches),
OUT/tracking/bench.json + bench.md (see breathvl.evaluation.bench) with the Powell
optimizer of the paper, and OUT/tracking-batched/ with the batched optimizer for
the methods of --batched-methods (the comparison of the two optimizers).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from breathvl.evaluation.bench import run_bench
from breathvl.registration.options import RegistrationOptions
from breathvl.sim.case import CaseSettings, generate_case
from breathvl.tracking.methods import METHODS
from breathvl.tracking.run import TrackOptions
from breathvl.tracking.tracker import TrackerSettings


def cached_case(root: Path, seed: int, frames: int, degradations: str = "default") -> Path:
    """The case folder of ``seed``, generated unless a matching one is there."""
    out = root / f"seed-{seed}"
    settings = CaseSettings(seed=seed, frames=frames, degradations=degradations)
    info = out / "case.json"
    if info.is_file():
        got = json.loads(info.read_text()).get("settings", {})
        if got.get("seed") == seed and got.get("frames") == frames and \
                got.get("degradations") == degradations and (out / "video.mp4").is_file():
            return out
    t0 = time.perf_counter()
    print(generate_case(out, settings, progress=False), f"({time.perf_counter() - t0:.0f} s)",
          flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--seeds", default="101,102,103,104,105")
    ap.add_argument("--frames", type=int, default=900)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--batched-methods", default="fam,breath-vl",
                    help="methods also run with the batched optimizer ('' = none)")
    ap.add_argument("--degradations", default="default",
                    help="the cases' degradations (default, heavy, none); cases other than "
                         "default are cached in OUT/cases-<degradations>/")
    ap.add_argument("--no-ablations", action="store_true",
                    help="no semantic-only/no-context and navigator/<part> rows")
    ap.add_argument("--jobs", type=int, default=1,
                    help="rows tracked in parallel processes (timings then share the cores)")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    root = args.out / ("cases" if args.degradations == "default"
                       else f"cases-{args.degradations}")
    cases = [cached_case(root, s, args.frames, args.degradations) for s in seeds]
    methods = [m for m in args.methods.split(",") if m]
    powell = RegistrationOptions(optimizer="powell")
    run_bench(cases, methods, args.out / "tracking",
              TrackOptions(settings=TrackerSettings(registration=powell)), progress=False,
              jobs=args.jobs, ablate_context=not args.no_ablations)
    print((args.out / "tracking" / "bench.md").read_text())
    batched = [m for m in args.batched_methods.split(",") if m]
    if batched:
        run_bench(cases, batched, args.out / "tracking-batched",
                  TrackOptions(settings=TrackerSettings(registration=RegistrationOptions(
                      optimizer="batched", max_evaluations=90))), progress=False)
        print((args.out / "tracking-batched" / "bench.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
