"""The ``breathvl models`` commands: train the shipped perception models."""

from __future__ import annotations

import argparse
from pathlib import Path

from breathvl.errors import BreathVLError


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    mo = sub.add_parser("models", help="train the shipped perception models (needs the "
                                       "train extra: torch)")
    msub = mo.add_subparsers(dest="models_command", required=True, metavar="COMMAND")
    tr = msub.add_parser(
        "train", help="generate cases, train, export, evaluate (and ship) both models",
        description="Generate the training and held-out cases (phantoms and maps built from "
                    "the real airway data), train the depth and landmark networks, export "
                    "them to ONNX (checked against torch) with their model cards, evaluate "
                    "them with `breathvl perception eval` on the held-out cases and, with "
                    "--ship, copy them into the library. Every stage is cached in --out: "
                    "a rerun resumes. Needs `pip install -e .[train]` (torch, CPU).")
    tr.add_argument("--out", type=Path, required=True, help="work folder (cases, checkpoints)")
    tr.add_argument("--ship", type=Path, default=None,
                    help="copy the models and cards here (make models: "
                         "breathvl/perception/models)")
    tr.add_argument("--no-real", action="store_true",
                    help="phantoms only (no ../shared/data/real)")
    tr.add_argument("--scope", choices=("renderer", "varied", "mixed"), default="renderer",
                    help="the training cases' look: renderer (default; the shipped "
                         "models), varied (a scope look per case: field-of-view mask, "
                         "vignetting, colour and gain, highlights, films, blur, JPEG; for "
                         "a real scope, docs/real-scopes.md), or mixed (varied and "
                         "renderer cases in turn)")
    tr.add_argument("--depth-scope-looks", type=float, default=None, metavar="FRACTION",
                    help="fraction of the depth network's training frames given a random "
                         "scope look on the fly (default 0.5; 0 = as rendered)")
    tr.add_argument("--depth-epochs", type=int, default=None, help="override the depth epochs")
    tr.add_argument("--landmark-epochs", type=int, default=None,
                    help="override the landmark epochs")
    tr.set_defaults(func=_cmd_models_train)


def _cmd_models_train(args: argparse.Namespace) -> int:
    try:
        from breathvl.training.pipeline import ModelsSettings, build_models
    except ImportError as err:
        raise BreathVLError(f"breathvl models needs the train extra ({err}); install it with "
                            "pip install -e '.[train]'") from None
    try:
        cfg = ModelsSettings.for_run(real=not args.no_real, depth_epochs=args.depth_epochs,
                                     landmark_epochs=args.landmark_epochs,
                                     train_scope=args.scope,
                                     depth_scope_looks=args.depth_scope_looks)
    except ValueError as err:  # a fraction outside [0, 1]
        raise BreathVLError(f"--depth-scope-looks: {err}") from None
    summary = build_models(args.out, args.ship, cfg)
    print(f"models in {summary['total_s']:.0f} s: " + ", ".join(
        f"{k} {v:.0f} s" for k, v in summary["timing_s"].items()))
    for p in summary["shipped"]:
        print(f"shipped -> {p}")
    return 0

