"""The ``breathvl track`` and ``breathvl bench`` commands and their common tracking options."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from breathvl.errors import BreathVLError

if TYPE_CHECKING:
    from breathvl.tracking.run import TrackOptions
    from breathvl.tracking.start import StartHint
    from breathvl.tracking.strategy import TrackerSettings


def _add_track_options(p: argparse.ArgumentParser) -> None:
    from breathvl.registration.options import DEFAULT_REGISTRATION as REG
    from breathvl.registration.options import OPTIMIZER_NAMES
    from breathvl.tracking.navigator_settings import NavigatorSettings

    NAV = NavigatorSettings()  # noqa: N806 - the defaults, read like REG

    p.add_argument("--live", action="store_true",
                   help="run the semantic loop in its own thread (latest frame wins; not "
                        "reproducible); default: replay, deterministic")
    p.add_argument("--every", type=int, default=None,
                   help="replay: request a proposal every N frames (default: the paper's "
                        "240 ms at the case's fps, the navigator's 120 ms; semantic-only: "
                        "every frame)")
    p.add_argument("--delay", type=int, default=None,
                   help="replay: a proposal arrives N frames after its frame (default as --every)")
    p.add_argument("--backend", default="atlas",
                   help="semantic backend: atlas, openai or atlas+openai (default atlas)")
    p.add_argument("--no-motion-context", action="store_true",
                   help="do not give the semantic backend the motion context (ablation)")
    p.add_argument("--depth-backend", choices=["auto", "shading", "onnx"], default="auto",
                   help="relative depth estimator (default auto: onnx when --depth-model "
                        "is given, else shading; onnx alone takes the shipped model)")
    p.add_argument("--depth-model", default=None,
                   help="ONNX depth model (with its .json card), or 'shipped' for the "
                        "shipped one; default none")
    p.add_argument("--landmark-model", default=None,
                   help="ONNX landmark model (with its .json card), or 'shipped' for the "
                        "shipped one; default none: lumens only")
    p.add_argument("--providers", default=None,
                   help="onnxruntime execution providers, comma-separated "
                        "(default CPUExecutionProvider)")
    p.add_argument("--optimizer", choices=list(OPTIMIZER_NAMES), default=None,
                   help=f"FAM optimizer of the paper's methods (default {REG.optimizer}, as in "
                        "the paper; the navigator refines with its own lockstep compass "
                        "search)")
    p.add_argument("--max-evaluations", type=int, default=None,
                   help=f"cost evaluations per frame (default {REG.max_evaluations}); for the "
                        f"navigator per refined hypothesis (default {NAV.max_evaluations})")
    p.add_argument("--render-width", type=int, default=None,
                   help=f"registration depth grid width, px (default {REG.render_width}; "
                        f"navigator {NAV.render_width})")
    p.add_argument("--frames", type=int, default=None, help="track only the first N frames")


def _track_options(args: argparse.Namespace, method: str) -> TrackOptions:
    from breathvl.perception.providers import parse_providers
    from breathvl.semantic.backend import VLM_BACKENDS
    from breathvl.tracking.run import TrackOptions

    # --base-url / --model (track only): the openai backend's server, else BREATHVL_VLM_*
    vlm = {k: v for k in ("base_url", "model") if (v := getattr(args, k, None)) is not None}
    if vlm and args.backend not in VLM_BACKENDS:
        raise BreathVLError("--base-url and --model are options of --backend "
                            + " and ".join(VLM_BACKENDS))
    return TrackOptions(
        method=method, live=args.live, every=args.every, delay=args.delay,
        start=_start(args),
        backend=args.backend, backend_options=vlm,
        depth_backend=args.depth_backend, depth_model=args.depth_model,
        landmark_model=args.landmark_model,
        providers=parse_providers(args.providers, blank_is_default=True),
        settings=_tracker_settings(args, method),
        frames=args.frames)


def _tracker_settings(args: argparse.Namespace, method: str) -> TrackerSettings:
    """The tracker's settings with ``--no-motion-context`` and the registration
    options the method takes (:meth:`~breathvl.tracking.strategy.Method.with_options`:
    ``--optimizer`` is refused for the navigator, which has one search of its own)."""
    from breathvl.tracking.methods import get_method
    from breathvl.tracking.strategy import UnsupportedOption
    from breathvl.tracking.tracker import TrackerSettings

    settings = TrackerSettings(use_motion_context=not args.no_motion_context)
    try:
        return get_method(method).with_options(settings, args.optimizer, args.max_evaluations,
                                               args.render_width)
    except UnsupportedOption as e:
        raise BreathVLError(f"--{e}") from None


def _start(args: argparse.Namespace) -> StartHint | None:
    """``--start-branch`` / ``--start-depth`` (track only) as a start hint."""
    from breathvl.tracking.start import StartHint

    branch, depth = getattr(args, "start_branch", None), getattr(args, "start_depth", None)
    if branch is None:
        if depth is not None:
            raise BreathVLError("--start-depth needs --start-branch")
        return None
    try:
        return StartHint(branch=branch, insertion_depth=0.0 if depth is None else depth)
    except ValueError as e:
        raise BreathVLError(f"--start-depth: {e}") from None


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from breathvl.tracking.methods import DEFAULT_METHOD, METHODS

    tr = sub.add_parser(
        "track", help="track a case's video: poses.tum, frames.jsonl, metrics.json",
        description="Track the video of a case folder with one method. Reads camera.json, "
                    "airway.ply, centerline.json and video.mp4 only; when the case has "
                    "ground truth, metrics.json is written too.")
    tr.add_argument("--case", type=Path, required=True, help="case folder")
    tr.add_argument("--method", choices=list(METHODS), default=DEFAULT_METHOD,
                    help=f"tracking method (default {DEFAULT_METHOD}, the shipped tracker; "
                         "breath-vl is the paper's method)")
    tr.add_argument("--out", type=Path, required=True, help="result folder")
    _add_track_options(tr)
    tr.add_argument("--base-url", default=None,
                    help="--backend openai or atlas+openai: the model server's API root, e.g. "
                         "http://127.0.0.1:8000/v1 (default BREATHVL_VLM_BASE_URL)")
    tr.add_argument("--model", default=None,
                    help="--backend openai or atlas+openai: the served model name (default "
                         "BREATHVL_VLM_MODEL)")
    tr.add_argument("--start-branch", metavar="NAME", default=None,
                    help="where the scope is at the first frame, when known: a branch of "
                         "the map (default: the method finds it; the paper's methods start "
                         "at insertion depth 0.05 of the root branch)")
    tr.add_argument("--start-depth", metavar="P", type=float, default=None,
                    help="with --start-branch: the insertion depth along it, in [0, 1] "
                         "(default 0)")
    tr.set_defaults(func=_cmd_track)

    be = sub.add_parser(
        "bench", help="every method on every case: bench.json and bench.md",
        description="Track each case with each method (replay mode), evaluate, and write "
                    "OUT/bench.json and OUT/bench.md (mean ± std per method, per case, "
                    "per-stage timing p50/p95, frames per second).")
    be.add_argument("--cases", type=Path, nargs="+", required=True, help="case folders")
    be.add_argument("--methods", default=",".join(METHODS),
                    help=f"comma-separated methods (default {','.join(METHODS)})")
    be.add_argument("--out", type=Path, required=True, help="output folder")
    be.add_argument("--no-context-ablation", action="store_true",
                    help="skip the semantic-only run without motion context")
    _add_track_options(be)
    be.set_defaults(func=_cmd_bench)


def _cmd_track(args: argparse.Namespace) -> int:
    from breathvl.metrics.evaluate import format_metrics_table
    from breathvl.tracking.run import track_case

    s = track_case(args.case, args.out, _track_options(args, args.method), progress=True)
    for line in s.describe():
        print(line)
    if s.metrics is not None:
        print(format_metrics_table(s.metrics))
    print(f"result -> {args.out}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from breathvl.evaluation.bench import run_bench
    from breathvl.tracking.methods import get_method

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        get_method(m)
    run_bench(args.cases, methods, args.out, _track_options(args, methods[0]),
              ablate_context=not args.no_context_ablation, progress=True)
    print((args.out / "bench.md").read_text())
    print(f"bench -> {args.out / 'bench.json'}")
    return 0

