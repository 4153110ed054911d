"""The ``breathvl vlm`` commands: train, build (``make vlm``) and serve the VLM."""

from __future__ import annotations

import argparse
from pathlib import Path

from breathvl.errors import BreathVLError

_EXTRA = "pip install -e '.[vlm]' (make setup installs it)"


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    vlm = sub.add_parser("vlm", help="the vision-language model: train, build, serve (needs "
                                     "the vlm extra: torch, transformers)")
    vsub = vlm.add_subparsers(dest="vlm_command", required=True, metavar="COMMAND")

    tr = vsub.add_parser(
        "train", help="train a VLM on `breathvl vqa export` records",
        description="Train a LLaVA-style model (SigLIP vision tower, Llama language model) "
                    "from scratch, with its own tokenizer, on the train split of VQA "
                    "exports; or, with --base, fine-tune a provided checkpoint with LoRA. "
                    "Writes a checkpoint that `breathvl vlm serve --model` serves, and "
                    "OUT/training.json. Needs " + _EXTRA + ".")
    tr.add_argument("--data", type=Path, nargs="+", required=True,
                    help="`breathvl vqa export` folders (their train split is trained on; "
                         "their test split answered at the end)")
    tr.add_argument("--out", type=Path, required=True, help="the checkpoint folder to write")
    tr.add_argument("--base", type=Path, default=None,
                    help="a checkpoint to fine-tune with LoRA (peft) instead of training "
                         "from scratch")
    tr.add_argument("--steps", type=int, default=None, help="optimizer steps (default 1500)")
    tr.add_argument("--batch-size", type=int, default=None, help="samples per step (16)")
    tr.add_argument("--lr", type=float, default=None,
                    help="peak learning rate (default 1e-3; 2e-4 with --base)")
    tr.add_argument("--no-context-fraction", type=float, default=None,
                    help="share of the samples shown without their motion context (0.3)")
    tr.add_argument("--wrong-context-fraction", type=float, default=None,
                    help="share of the samples with a context shown with a misleading one "
                         "(another frame's of the same case) and the true answer (0)")
    tr.add_argument("--size", choices=("small", "tiny"), default="small",
                    help="the model's size from scratch: small (the shipped model) or tiny "
                         "(tests)")
    tr.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                    help="where to train (auto: CUDA when there is one)")
    tr.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    tr.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    tr.add_argument("--validate", type=int, default=None,
                    help="test-split samples answered at the end (default 100; 0: none)")
    tr.set_defaults(func=_cmd_train)

    bu = vsub.add_parser(
        "build", help="make vlm: cases, export, training, evaluation, model card (and ship)",
        description="Generate the training and evaluation phantoms (seeds kept apart from "
                    "the bench's and the perception models'), export them, train the VLM, "
                    "serve it with `breathvl vlm serve` and measure it with `breathvl vqa "
                    "eval --backend openai` on the unseen phantoms beside the atlas, write "
                    "the model card and, with --ship, copy the model into the library. "
                    "Every stage is cached in --out. Needs " + _EXTRA + ".")
    bu.add_argument("--out", type=Path, required=True, help="work folder")
    bu.add_argument("--ship", type=Path, default=None,
                    help="copy the model here (make vlm: breathvl/vlm/model)")
    bu.add_argument("--steps", type=int, default=None, help="override the training steps")
    bu.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    bu.add_argument("--workers", type=int, default=2, help="cases generated at a time")
    bu.set_defaults(func=_cmd_build)

    se = vsub.add_parser(
        "serve", help="serve a VLM with an existing OpenAI-compatible engine (transformers "
                      "serve, CPU)",
        description="Start `transformers serve` on the model (default: the shipped one), "
                    "wait until it answers, and print `serving MODEL_ID at "
                    "http://HOST:PORT/v1` as the first line of stdout: the base URL and "
                    "model of the openai backend (BREATHVL_VLM_BASE_URL, "
                    "BREATHVL_VLM_MODEL). Runs until stopped (SIGTERM, Ctrl+C). Needs "
                    + _EXTRA + ".")
    se.add_argument("--model", type=Path, default=None,
                    help="model folder (default: the shipped breathvl/vlm/model)")
    se.add_argument("--host", default="127.0.0.1", help="listen address (default 127.0.0.1)")
    se.add_argument("--port", type=int, default=8000, help="listen port (default 8000)")
    se.add_argument("--threads", type=int, default=None,
                    help="CPU threads of the engine (OMP_NUM_THREADS; default: all)")
    se.add_argument("--timeout", type=float, default=180.0,
                    help="s to wait for the engine to answer (default 180)")
    se.set_defaults(func=_cmd_serve)


def _cmd_train(args: argparse.Namespace) -> int:
    try:
        from breathvl.vlm.architecture import SMALL, TINY
        from breathvl.vlm.train import VlmTrainSettings, train_vlm
    except ImportError as err:
        raise BreathVLError(f"breathvl vlm train needs the vlm extra ({err}): {_EXTRA}") from None
    given = {"steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
             "no_context_fraction": args.no_context_fraction,
             "wrong_context_fraction": args.wrong_context_fraction, "threads": args.threads,
             "seed": args.seed, "validate": args.validate}
    options = {k: v for k, v in given.items() if v is not None}
    if args.base is not None and args.lr is None:
        options["lr"] = 2e-4
    settings = VlmTrainSettings(spec=TINY if args.size == "tiny" else SMALL,
                                device=args.device, **options)
    summary = train_vlm(args.data, args.out, settings, base=args.base,
                        log=lambda m: print(m, flush=True))
    print(f"vlm -> {args.out} ({summary['parameters'] / 1e6:.2f} M parameters, "
          f"{summary['timing_s']['total']:.0f} s)")
    return 0


def _cmd_build(args: argparse.Namespace) -> int:
    try:
        from breathvl.vlm.pipeline import BuildSettings, build_vlm
    except ImportError as err:
        raise BreathVLError(f"breathvl vlm build needs the vlm extra ({err}): {_EXTRA}") from None
    summary = build_vlm(args.out, args.ship, BuildSettings.for_run(
        steps=args.steps, threads=args.threads, workers=args.workers), progress=True)
    print(f"vlm built in {summary['total_s']:.0f} s: " + ", ".join(
        f"{k} {v:.0f} s" for k, v in summary["timing_s"].items()))
    for p in summary["shipped"]:
        print(f"shipped -> {p}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from breathvl.vlm.engine import serve

    return serve(args.model, args.host, args.port, args.threads, args.timeout)
