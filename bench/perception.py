"""Perception with and without the learned models (issue "learned perception").

    python bench/perception.py --out out/bench [--seeds 101,...] [--methods fam,breath-vl]
                               [--configs shading,learned-depth,learned-all]

1. ``breathvl perception eval`` on the held-out cases of ``make models``
   (breathvl.training.cases.default_plan().eval: phantom seeds 2001-2004 and, when
   ../shared/data/real is there, two real maps), generated into OUT/perception-cases
   once: depth AbsRel / δ<1.25, landmark F1 and latency of every backend ->
   OUT/perception-eval/perception.json.
2. Tracking of the five bench cases (bench/case_sets.py's phantoms, cached) with each
   perception configuration, everything else the default:
   ``shading`` (no learned model: shading depth, lumens; the default configuration,
   ``depth_backend`` ``auto``), ``learned-depth`` (the shipped depth model, lumens),
   ``learned-all`` (the shipped depth and landmark models) -> OUT/perception/<config>/bench.json, and one
   table OUT/perception/perception.md. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

from breathvl.airway.real_sources import real_data_dir
from breathvl.evaluation.bench import run_bench
from breathvl.perception.shipped import SHIPPED, shipped_model
from breathvl.thread_pools import limit_thread_pools
from breathvl.tracking.run import TrackOptions
from breathvl.training.cases import default_plan, generate_all

sys.path.insert(0, str(Path(__file__).resolve().parent))
from case_sets import cached_phantom  # noqa: E402

CONFIGS: dict[str, TrackOptions] = {
    "shading": TrackOptions(depth_backend="shading"),
    "learned-depth": TrackOptions(depth_backend="onnx"),
    "learned-all": TrackOptions(depth_backend="onnx", landmark_model=SHIPPED),
}


def _row(config: str, method: str, m: dict[str, Any]) -> str:
    mean, t = m["mean"], m["timing_ms"]

    def f(v: Any, scale: float = 1.0, d: int = 2) -> str:
        return "-" if v is None else f"{scale * v:.{d}f}"

    return (f"| {config} | {method} | {f(mean['ate_trans_mm'])} | {f(mean['ate_rot_deg'], d=1)} "
            f"| {f(mean['sr5'], 100, 1)} | {f(mean['sr10'], 100, 1)} | "
            f"{f(mean['branch_acc'], d=3)} | {f(t['perception']['p50'], d=1)} | "
            f"{f(t['frame']['p50'], d=1)} | {f(m['fps'], d=1)} |")


def main() -> int:
    limit_thread_pools()  # one BLAS and one OpenCV thread, as the breathvl command
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--seeds", default="101,102,103,104,105")
    ap.add_argument("--frames", type=int, default=900)
    ap.add_argument("--methods", default="fam,breath-vl")
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--skip-eval", action="store_true", help="only the tracking part")
    args = ap.parse_args()
    if shipped_model("depth") is None or shipped_model("landmarks") is None:
        raise SystemExit("no shipped models in breathvl/perception/models: run make models")
    if not args.skip_eval:
        plan = default_plan(real=real_data_dir().is_dir())
        dirs = generate_all(plan.eval, args.out / "perception-cases",
                            args.out / "perception-real-maps")
        res = subprocess.run([sys.executable, "-m", "breathvl.cli", "perception", "eval",
                              "--cases", *map(str, dirs), "--out",
                              str(args.out / "perception-eval")], text=True)
        if res.returncode != 0:
            return res.returncode
    cases = [cached_phantom(args.out / "phantoms", int(s), args.frames) for s in args.seeds.split(",")]
    methods = [m for m in args.methods.split(",") if m]
    lines = ["| perception | method | ATE trans mm | ATE rot deg | SR-5 % | SR-10 % | branch acc "
             "| perception p50 ms | frame p50 ms | fps |", "|---|---|---|---|---|---|---|---|---|---|"]
    for config in [c for c in args.configs.split(",") if c]:
        report = run_bench(cases, methods, args.out / "perception" / config, CONFIGS[config],
                           ablate_context=False)
        lines += [_row(config, m, r) for m, r in report["methods"].items()]
        print(lines[-1], flush=True)
    table = "\n".join(lines) + "\n"
    (args.out / "perception" / "perception.md").write_text(table)
    print(table)
    print(json.dumps({"cases": [str(c) for c in cases]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
