"""The ``breathvl`` command: argument parsing and error mapping, nothing else.

Each subcommand calls one library function. Library errors (BreathVLError) become a
one-line message on stderr and exit code 2; bad arguments exit 2 through argparse. A
stdout closed by its reader (``breathvl eval | head``) ends the command quietly with
exit code 141 (128 + SIGPIPE, what a shell reports for a command a closed pipe
stopped).
The parser of each command group is in its own module (:mod:`.sim`, :mod:`.maps`,
:mod:`.evaluation`, :mod:`.tracking`, :mod:`.vqa`, :mod:`.perception`,
:mod:`.camera`, :mod:`.models`, :mod:`.vlm`); ``python -m breathvl.cli`` runs :func:`main`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from breathvl import __version__
from breathvl.cli import (
    camera,
    evaluation,
    maps,
    models,
    perception,
    sim,
    tracking,
    vlm,
    vqa,
)
from breathvl.errors import BreathVLError
from breathvl.thread_pools import limit_thread_pools


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="breathvl",
        description="BREATH-VL navigator: 6-DoF bronchoscope localization in CT coordinates. "
                    "Generate phantom cases, check airway maps, evaluate trajectories.")
    parser.add_argument("--version", action="version", version=f"breathvl {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (sim, maps, evaluation, tracking, vqa, vlm, perception, camera, models):
        group.add_commands(sub)
    return parser


STDOUT_CLOSED = 141
"""The exit code when stdout's reader went away (128 + SIGPIPE, as a shell reports)."""


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            return _main(argv)
        except SystemExit as e:  # argparse's --help swallows a failed write
            if e.code in (0, None) and stdout_has_no_reader():
                raise BrokenPipeError from None
            raise
        finally:
            sys.stdout.flush()  # a closed pipe shows here, not as noise at exit
    except BrokenPipeError:
        return stdout_closed()


def one_line(message: str) -> str:
    """An error message as the one line the CLI prints (lines joined by "; ")."""
    return "; ".join(line.strip() for line in message.splitlines() if line.strip())


def stdout_has_no_reader() -> bool:
    """Whether stdout is a pipe whose reader has gone (poll says POLLERR; False
    where poll cannot tell)."""
    import select

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):
        return False


def stdout_closed() -> int:
    """Point stdout at /dev/null (what is still buffered goes nowhere, quietly, at
    exit) and return :data:`STDOUT_CLOSED`: Python's recipe for SIGPIPE."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no file descriptor (a captured stdout)
        pass
    return STDOUT_CLOSED


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # third-party libraries (PyOpenGL, trimesh) log chatter at INFO; keep them at WARNING
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("breathvl").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        limit_thread_pools()  # BREATHVL_BLAS_THREADS, BREATHVL_OPENCV_THREADS: 1 each
        return int(args.func(args))
    except BreathVLError as e:
        print(f"breathvl: error: {one_line(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
