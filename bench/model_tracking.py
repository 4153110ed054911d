"""Tracking on rendered cases with two sets of learned models, side by side.

    python bench/model_tracking.py --models A_DIR --models B_DIR --out out/bench/models
                                   [--seeds 101,102,103] [--frames 300]
                                   [--configs learned-depth,learned-all]

Each DIR holds depth.onnx and landmarks.onnx with their cards (the shipped
breathvl/perception/models, or `breathvl models train --out W`'s W/onnx). The cases
are bench/case_sets.py's phantoms (cached in OUT/phantoms); `fam`, `breath-vl` and `navigator` run
with the learned depth (``learned-depth``) and with the learned depth and landmarks
(``learned-all``), everything else the default. Writes
OUT/<models dir name>/<config>/bench.json + bench.md and prints each table.
How docs/real-scopes.md compares the varied-look models with the shipped ones.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from breathvl.evaluation.bench import run_bench
from breathvl.thread_pools import limit_thread_pools
from breathvl.tracking.run import TrackOptions

sys.path.insert(0, str(Path(__file__).resolve().parent))
from case_sets import cached_phantom  # noqa: E402

METHODS = ("fam", "breath-vl", "navigator")
CONFIGS = ("learned-depth", "learned-all")


def main() -> int:
    limit_thread_pools()  # one BLAS and one OpenCV thread, as the breathvl command
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, action="append", required=True,
                    help="a folder with depth.onnx and landmarks.onnx (repeat)")
    ap.add_argument("--out", type=Path, default=Path("out/bench/models"))
    ap.add_argument("--seeds", default="101,102,103")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--configs", default=",".join(CONFIGS),
                    help="which of the configurations to run")
    args = ap.parse_args()
    configs = [c for c in args.configs.split(",") if c]
    if not configs or any(c not in CONFIGS for c in configs):
        raise SystemExit(f"--configs: choose from {', '.join(CONFIGS)}, got {args.configs!r}")
    cases = [cached_phantom(args.out / "phantoms", int(s), args.frames)
             for s in args.seeds.split(",")]
    for models in args.models:
        depth, landmarks = str(models / "depth.onnx"), str(models / "landmarks.onnx")
        options_of = {"learned-depth": TrackOptions(depth_backend="onnx", depth_model=depth),
                      "learned-all": TrackOptions(depth_backend="onnx", depth_model=depth,
                                                  landmark_model=landmarks)}
        for config in configs:
            options = options_of[config]
            out = args.out / models.name / config
            run_bench(cases, list(METHODS), out, options, ablate_context=False)
            print(f"## {models} {config}\n")
            print((out / "bench.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
