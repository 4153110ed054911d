"""Busy processes beside a command: the machine as loaded as when other work runs.

    python bench/cpu_hog.py [--procs 2] [--seconds 600] [-- COMMAND ...]

Starts ``--procs`` processes that spin on the CPU (pure Python arithmetic, no I/O,
no memory to speak of) and stop by themselves after ``--seconds``. With a COMMAND
it runs it while they spin, stops them as soon as it ends, and exits with its exit
code; without one it waits for the hogs. A hog also stops when this process dies
(it checks that its parent is still the one that started it).

Issue 29's tests that hold under load are checked this way, e.g.

    python bench/cpu_hog.py --procs 2 -- .venv/bin/pytest -q tests/integration/test_session_limit.py
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time


def spin(seconds: float, parent: int) -> None:
    """Busy until ``seconds`` have passed or the parent is gone."""
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end and os.getppid() == parent:
        for i in range(200_000):
            x = (x * 31 + i) % 1_000_003


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--procs", type=int, default=2, help="busy processes (default 2)")
    ap.add_argument("--seconds", type=float, default=600.0,
                    help="each stops by itself after this long (default 600)")
    ap.add_argument("command", nargs=argparse.REMAINDER,
                    help="run this beside the hogs (after --); its exit code is ours")
    args = ap.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if args.procs < 1 or args.seconds <= 0:
        ap.error("--procs must be >= 1 and --seconds > 0")
    ctx = mp.get_context("spawn")
    hogs = [ctx.Process(target=spin, args=(args.seconds, os.getpid()), daemon=True)
            for _ in range(args.procs)]
    for h in hogs:
        h.start()
    print(f"cpu_hog: {args.procs} busy processes for at most {args.seconds:g} s "
          f"(pids {', '.join(str(h.pid) for h in hogs)})", file=sys.stderr, flush=True)
    try:
        if not command:
            for h in hogs:
                h.join()
            return 0
        return subprocess.call(command)
    finally:
        for h in hogs:
            if h.is_alive():
                h.terminate()
            h.join(5)


if __name__ == "__main__":
    sys.exit(main())
