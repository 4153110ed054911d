"""Benchmark: how long a synthetic case takes to generate on this machine.

Prints the wall time of the map (phantom) stage and of the frame stage (trajectory,
rendering, degradations, labels, video encoding), and writes bench.json beside the
case. A measurement, not a test: nothing is asserted.

    .venv/bin/python bench/case_generation.py --frames 1000 --out out/bench
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from breathvl.sim.case import CaseSettings, generate_case


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--degradations", default="default")
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    args = ap.parse_args()
    case_dir = args.out / f"case_seed{args.seed}_{args.frames}"
    t0 = time.perf_counter()
    summary = generate_case(case_dir, CaseSettings(seed=args.seed, frames=args.frames,
                                                   degradations=args.degradations),
                            progress=True)
    total = time.perf_counter() - t0
    info = json.loads((case_dir / "case.json").read_text())
    result = {
        "frames": args.frames, "seed": args.seed, "degradations": args.degradations,
        "total_s": round(total, 2), "map_s": info["timing_s"]["map"],
        "frames_s": info["timing_s"]["render"],
        "ms_per_frame": round(1000 * info["timing_s"]["render"] / args.frames, 1),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "opengl_platform": os.environ.get("PYOPENGL_PLATFORM", "egl"),
    }
    (args.out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    print(summary)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
