"""The tracking benchmark (issue 26): every method on the tuning and the held-out
case sets of bench/case_sets.py, generated once and cached.

    python bench/tracking.py --out out/bench [--set all|held-out,tuning,...]
        [--methods navigator,breath-vl,...] [--no-ablations] [--no-semantic-rates]

Writes OUT/cases/<case>/ (reused when its case.json matches), OUT/tracking/<set>/
bench.json + bench.md (see breathvl.evaluation.bench) with the Powell optimizer of the
paper, and OUT/tracking/summary.md: the held-out set as the headline, the tuning set
beside it, the semantic-rate rows, the divergence rows (each divergent case against
the same case without) and the tracking-state calibration
(breathvl.evaluation.bench_summary). Settings are chosen on the tuning set only.
With --batched-methods, OUT/tracking-batched/<set>/ compares the batched optimizer.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from breathvl.evaluation.bench import bench_options, run_bench
from breathvl.evaluation.bench_summary import format_summary
from breathvl.registration.options import RegistrationOptions
from breathvl.thread_pools import limit_thread_pools
from breathvl.tracking.methods import METHODS
from breathvl.tracking.run import TrackOptions
from breathvl.tracking.tracker import TrackerSettings

sys.path.insert(0, str(Path(__file__).resolve().parent))
from case_sets import SETS, cached_case, set_cases  # noqa: E402  (a sibling script)


def main() -> int:
    limit_thread_pools()  # one BLAS and one OpenCV thread, as the breathvl command
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--set", default="all",
                    help="comma-separated sets of bench/case_sets.py (tuning, held-out, "
                         "tuning-divergence, held-out-divergence) or all")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--batched-methods", default="",
                    help="methods also run with the batched optimizer (e.g. fam,breath-vl)")
    ap.add_argument("--no-ablations", action="store_true",
                    help="no semantic-only/no-context and navigator/<part> rows")
    ap.add_argument("--no-semantic-rates", action="store_true",
                    help="no navigator/semantic-<rate> rows")
    ap.add_argument("--only", default="",
                    help="track only these cases of the sets (comma-separated names)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="rows tracked in parallel processes (timings then share the cores)")
    args = ap.parse_args()
    sets = list(SETS) if args.set == "all" else args.set.split(",")
    only = {c for c in args.only.split(",") if c}
    methods = [m for m in args.methods.split(",") if m]
    powell = bench_options()
    reports: dict[str, dict] = {}
    kinds: dict[str, str] = {}
    pairs: dict[str, str] = {}
    for name in sets:
        chosen = [c for c in set_cases(name) if not only or c.name in only]
        if not chosen:
            continue
        kinds.update({c.name: c.kind for c in chosen})
        pairs.update({c.name: c.same_as for c in chosen if c.same_as is not None})
        dirs = [cached_case(args.out, c) for c in chosen]
        # the divergence sets: the methods only, to hold against their set's cases
        extras = not name.endswith("-divergence")
        reports[name] = run_bench(dirs, methods, args.out / "tracking" / name, powell,
                                  progress=False, jobs=args.jobs,
                                  ablate_context=extras and not args.no_ablations,
                                  semantic_rates=extras and not args.no_semantic_rates)
        batched = [m for m in args.batched_methods.split(",") if m]
        if batched:
            run_bench(dirs, batched, args.out / "tracking-batched" / name,
                      TrackOptions(settings=TrackerSettings(registration=RegistrationOptions(
                          optimizer="batched", max_evaluations=90))), progress=False)
    summary = format_summary(reports, kinds, pairs)
    (args.out / "tracking" / "summary.md").write_text(summary)
    print(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
