"""The ``breathvl`` command: argument parsing and error mapping, nothing else.

Each subcommand calls one library function. Library errors (BreathVLError) become a
one-line message on stderr and exit code 2; bad arguments exit 2 through argparse.
The parser of each command group is in its own module (:mod:`.sim`, :mod:`.maps`,
:mod:`.evaluation`, :mod:`.tracking`, :mod:`.vqa`, :mod:`.perception`,
:mod:`.camera`, :mod:`.models`); ``python -m breathvl.cli`` runs :func:`main`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from breathvl import __version__
from breathvl.cli import camera, evaluation, maps, models, perception, sim, tracking, vqa
from breathvl.errors import BreathVLError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="breathvl",
        description="BREATH-VL navigator: 6-DoF bronchoscope localization in CT coordinates. "
                    "Generate phantom cases, check airway maps, evaluate trajectories.")
    parser.add_argument("--version", action="version", version=f"breathvl {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (sim, maps, evaluation, tracking, vqa, perception, camera, models):
        group.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # third-party libraries (PyOpenGL, trimesh) log chatter at INFO; keep them at WARNING
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("breathvl").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        return int(args.func(args))
    except BreathVLError as e:
        print(f"breathvl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
