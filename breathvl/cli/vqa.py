"""The ``breathvl vqa`` commands: fine-tuning data and semantic-module metrics."""

from __future__ import annotations

import argparse
from pathlib import Path

from breathvl.errors import BreathVLError


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    vqa = sub.add_parser("vqa", help="fine-tuning data for the VLM and semantic-module metrics")
    vsub = vqa.add_subparsers(dest="vqa_command", required=True, metavar="COMMAND")

    ex = vsub.add_parser(
        "export", help="VQA records of labelled cases in InternVL's fine-tuning format",
        description="Per labelled frame: the image (448x448 JPEG, OUT/images/<case>/), the "
                    "motion context from the ground truth and the answer in the openai "
                    "backend's schema, as InternVL conversation JSONL (OUT/train.jsonl, "
                    "OUT/test.jsonl), InternVL meta files (OUT/meta_train.json, "
                    "OUT/meta_test.json) and OUT/manifest.json. Split by case.")
    ex.add_argument("--cases", type=Path, nargs="+", required=True, help="case folders")
    ex.add_argument("--out", type=Path, required=True,
                    help="output folder (new, empty, or a previous export, which is replaced)")
    ex.add_argument("--every", type=int, default=1,
                    help="keep every K-th labelled frame of each case (default 1: all)")
    split = ex.add_mutually_exclusive_group()
    split.add_argument("--test-fraction", type=float, default=0.2,
                       help="share of the cases in the test split (default 0.2)")
    split.add_argument("--test-cases", nargs="+", metavar="NAME", default=None,
                       help="the test cases by folder name (instead of --test-fraction)")
    ex.add_argument("--seed", type=int, default=0, help="seed of the case split (default 0)")
    ex.add_argument("--image-size", type=int, default=448,
                    help="side of the model image, px (default 448, the only size supported)")
    ex.add_argument("--prompt", type=Path, default=None,
                    help="prompt file (default: the packaged brea-vl-v1.json, as the openai "
                         "backend)")
    ex.set_defaults(func=_cmd_vqa_export)

    ev = vsub.add_parser(
        "eval", help="a semantic backend over labelled frames, with and without motion context",
        description="Run the backend on every selected labelled frame twice (with the "
                    "ground-truth motion context and without) and write OUT/semantic.json, "
                    "OUT/semantic.md (the table, also printed) and OUT/predictions.jsonl.")
    ev.add_argument("--cases", type=Path, nargs="+", required=True, help="case folders")
    ev.add_argument("--backend", default="atlas",
                    help="semantic backend: atlas, openai or atlas+openai (default atlas)")
    ev.add_argument("--base-url", default=None,
                    help="openai backend: the server's base URL (default BREATHVL_VLM_BASE_URL)")
    ev.add_argument("--model", default=None,
                    help="openai backend: the model name (default BREATHVL_VLM_MODEL)")
    ev.add_argument("--prompt", type=Path, default=None,
                    help="openai backend: the prompt file (default: the packaged one)")
    ev.add_argument("--every", type=int, default=1,
                    help="use every K-th labelled frame of each case (default 1: all)")
    ev.add_argument("--frames", type=int, default=None,
                    help="use at most the first N selected frames of each case")
    ev.add_argument("--out", type=Path, required=True, help="output folder")
    ev.set_defaults(func=_cmd_vqa_eval)


def _cmd_vqa_export(args: argparse.Namespace) -> int:
    from breathvl.vqa.export import ExportSettings, export_vqa

    settings = ExportSettings(
        every=args.every, test_fraction=args.test_fraction,
        test_cases=tuple(args.test_cases) if args.test_cases is not None else None,
        seed=args.seed, image_size=args.image_size, prompt=args.prompt)
    print(export_vqa(args.cases, args.out, settings, progress=True))
    return 0


def _cmd_vqa_eval(args: argparse.Namespace) -> int:
    from breathvl.vqa.semantic_eval import evaluate_backend

    options = {k: v for k, v in (("base_url", args.base_url), ("model", args.model),
                                 ("prompt_file", args.prompt)) if v is not None}
    from breathvl.semantic.backend import VLM_BACKENDS

    if options and args.backend not in VLM_BACKENDS:
        raise BreathVLError("--base-url, --model and --prompt are options of --backend "
                            + " and ".join(VLM_BACKENDS))
    evaluate_backend(args.cases, args.backend, args.out, options, every=args.every,
                     frames=args.frames, progress=True)
    print((args.out / "semantic.md").read_text())
    print(f"semantic metrics -> {args.out / 'semantic.json'}")
    return 0

