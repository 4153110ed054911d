"""The ``breathvl perception`` commands: the perception backends alone."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    pe = sub.add_parser("perception", help="the perception backends alone (depth, landmarks)")
    psub = pe.add_subparsers(dest="perception_command", required=True, metavar="COMMAND")

    ev = psub.add_parser(
        "eval", help="depth and landmark metrics and latency of every available backend",
        description="Run every available perception backend over the frames with ground "
                    "truth of each case and write OUT/perception.json and OUT/perception.md "
                    "(the table, also printed). Depth backends: shading, and onnx when a "
                    "depth model is given or shipped; AbsRel and delta<1.25 after median "
                    "scaling, against depth.npz or, without it, the ray cast of the map at "
                    "the ground-truth pose. Landmark backends: lumens (named after the "
                    "branches visible from the ground-truth pose: an upper bound of the "
                    "tracker's), and onnx when a landmark model is given or shipped; F1@0.1 "
                    "and F1@1. Latency p50/p95 per call, ms, under the keys depth/shading, "
                    "depth/onnx, landmarks/lumens, landmarks/onnx.")
    ev.add_argument("--cases", type=Path, nargs="+", required=True, help="case folders")
    ev.add_argument("--out", type=Path, required=True, help="output folder")
    ev.add_argument("--depth-model", type=Path, default=None,
                    help="ONNX depth model (card beside it), or 'shipped'; default the "
                         "shipped one")
    ev.add_argument("--landmark-model", type=Path, default=None,
                    help="ONNX landmark model (card beside it), or 'shipped'; default the "
                         "shipped one")
    ev.add_argument("--no-shipped", action="store_true",
                    help="do not fall back to the shipped models (onnx backends only with "
                         "--depth-model / --landmark-model)")
    ev.add_argument("--frames", type=int, default=None,
                    help="use at most the first N frames of each case (default all)")
    ev.add_argument("--providers", default=None, metavar="P1,P2",
                    help="onnxruntime execution providers, comma-separated, in priority "
                         "order (default CPUExecutionProvider); an unavailable one is an error")
    ev.set_defaults(func=_cmd_perception_eval)


def _cmd_perception_eval(args: argparse.Namespace) -> int:
    from breathvl.evaluation.perception import evaluate_perception
    from breathvl.perception.providers import parse_providers

    evaluate_perception(args.cases, args.out, depth_model=args.depth_model,
                        landmark_model=args.landmark_model, shipped=not args.no_shipped,
                        frames=args.frames, providers=parse_providers(args.providers),
                        progress=True)
    print((args.out / "perception.md").read_text())
    print(f"perception metrics -> {args.out / 'perception.json'}")
    return 0

