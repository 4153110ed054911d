"""The ``breathvl`` command: argument parsing and error mapping, nothing else.

Each subcommand calls one library function. Library errors (BreathVLError) become a
one-line message on stderr and exit code 2; bad arguments exit 2 through argparse.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from breathvl import __version__
from breathvl.errors import BreathVLError

if TYPE_CHECKING:
    from breathvl.tracking.run import TrackOptions

Handler = Callable[[argparse.Namespace], int]


# ---- sim ---------------------------------------------------------------------------
def _add_sim(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    sim = sub.add_parser("sim", help="phantom airways and synthetic bronchoscopy cases")
    ssub = sim.add_subparsers(dest="sim_command", required=True, metavar="COMMAND")

    ph = ssub.add_parser("phantom", help="generate a phantom airway map (mesh + named tree)")
    ph.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ph.add_argument("--out", type=Path, required=True, help="output folder")
    ph.set_defaults(func=_cmd_sim_phantom)

    case = ssub.add_parser(
        "case", help="generate a case: phantom (or given map), trajectory, video, labels",
        description="Write a case folder: airway.ply, centerline.json, camera.json, "
                    "video.mp4, poses_gt.tum, labels.jsonl, case.json.")
    case.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    case.add_argument("--frames", type=int, default=300, help="number of frames (default 300)")
    case.add_argument("--out", type=Path, required=True, help="output folder")
    case.add_argument("--degradations", choices=["none", "default", "heavy"], default="default",
                      help="how often frames are degraded (default: default)")
    case.add_argument("--mesh", type=Path, help="render through this airway mesh instead of a "
                      "phantom (STL, PLY, OBJ, VTK, VTP); needs --centerline")
    case.add_argument("--centerline", type=Path, help="centerline.json of --mesh")
    case.add_argument("--fps", type=float, default=15.0, help="frame rate (default 15)")
    case.add_argument("--width", type=int, default=200, help="image width, px (default 200)")
    case.add_argument("--height", type=int, default=200, help="image height, px (default 200)")
    case.add_argument("--focal", type=float, default=None,
                      help="focal length fx = fy, px (default 127 at 200 px, scaled with width)")
    case.add_argument("--depth", action="store_true",
                      help="also write ground-truth depth maps (depth.npz, mm, float16)")
    case.set_defaults(func=_cmd_sim_case)


def _cmd_sim_phantom(args: argparse.Namespace) -> int:
    from breathvl.airway.io import save_map
    from breathvl.sim.phantom import generate_phantom

    amap = generate_phantom(args.seed, progress=True)
    save_map(args.out, amap)
    print(f"phantom seed {args.seed}: {len(amap.tree)} branches, {len(amap.mesh.faces)} "
          f"triangles -> {args.out}")
    return 0


def _cmd_sim_case(args: argparse.Namespace) -> int:
    from breathvl.sim.case import CaseSettings, generate_case

    if (args.mesh is None) != (args.centerline is None):
        print("breathvl sim case: error: --mesh and --centerline go together", file=sys.stderr)
        return 2
    settings = CaseSettings(seed=args.seed, frames=args.frames, degradations=args.degradations,
                            fps=args.fps, width=args.width, height=args.height,
                            focal=args.focal, write_depth=args.depth)
    summary = generate_case(args.out, settings, mesh=args.mesh, centerline=args.centerline,
                            progress=True)
    print(summary)
    return 0


# ---- map ---------------------------------------------------------------------------
def _add_map(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    m = sub.add_parser("map", help="check, repair and build airway maps")
    msub = m.add_subparsers(dest="map_command", required=True, metavar="COMMAND")
    # MAP-COMMANDS (owned by the airway helper; parsing only, work in breathvl.airway)
    chk = msub.add_parser("check", help="list the problems of a mesh and its centerline tree")
    chk.add_argument("--mesh", type=Path, required=True, help="airway mesh (STL, PLY, OBJ, VTK)")
    chk.add_argument("--centerline", type=Path, required=True, help="centerline.json")
    chk.set_defaults(func=_cmd_map_check)

    rep = msub.add_parser("repair", help="write a repaired copy of an airway mesh")
    rep.add_argument("--mesh", type=Path, required=True, help="input mesh")
    rep.add_argument("--out", type=Path, required=True, help="output mesh (suffix = format)")
    rep.add_argument("--scale", type=float, default=1.0,
                     help="multiply coordinates by this (1000: metres -> mm; default 1)")
    rep.set_defaults(func=_cmd_map_repair)

    fp = msub.add_parser("from-polylines",
                         help="build a map (mesh + named tree with landmarks) from "
                              "root-to-leaf centerline polylines (OBJ)")
    fp.add_argument("--mesh", type=Path, required=True, help="airway mesh")
    fp.add_argument("--polylines", type=Path, nargs="+", required=True,
                    help="one OBJ polyline per root-to-leaf path")
    fp.add_argument("--out", type=Path, required=True,
                    help="output folder (airway.ply, centerline.json)")
    fp.add_argument("--orientation", choices=["LPS", "RAS"], default="LPS",
                    help="patient frame of the inputs (default LPS, as 3D Slicer writes)")
    fp.set_defaults(func=_cmd_map_from_polylines)

    bd = msub.add_parser(
        "build", help="a named map (mesh, centerline tree, anatomical names) from a "
                      "segmentation, a mesh or centerlines",
        description="Build airway.ply, centerline.json (anatomical names, radii, landmarks), "
                    "map.html (the named tree in two views, to check at a glance) and "
                    "build.json (orientation, names per level, ambiguous names, timings) "
                    "from one input.")
    src = bd.add_mutually_exclusive_group()
    src.add_argument("--segmentation", type=Path,
                     help="airway mask: NIfTI (.nii, .nii.gz: the affine gives mm and the "
                          "orientation), or .npz/.npy with --spacing")
    src.add_argument("--centerlines", type=Path, nargs="+",
                     help="root-to-leaf OBJ polylines (with --mesh), or one VTK line graph "
                          "with a 'radius' point field (.vtu/.vtk/.vtp), swept into a surface")
    bd.add_argument("--mesh", type=Path,
                    help="closed airway lumen surface (STL, PLY, OBJ, VTK, VTP, VTU); alone, "
                         "or with OBJ --centerlines")
    bd.add_argument("--orientation", choices=["RAS", "LPS", "auto"], default=None,
                    help="patient frame of the input (default: what the file declares, "
                         "else inferred from the anatomy; auto: always inferred)")
    bd.add_argument("--scale", type=float, default=1.0,
                    help="multiply coordinates by this to get mm (default 1)")
    bd.add_argument("--spacing", type=float, default=None,
                    help="voxel size in mm (meshes and swept centerlines: default fit to "
                         "the airway; .npz/.npy masks: required)")
    bd.add_argument("--out", type=Path, required=True, help="output folder")
    bd.set_defaults(func=_cmd_map_build)


def _cmd_map_build(args: argparse.Namespace) -> int:
    from breathvl.airway.assemble import build_named_map, write_built_map

    if args.mesh is None and args.centerlines is None and args.segmentation is None:
        raise BreathVLError("give --mesh, --segmentation or --centerlines")
    if args.mesh is not None and args.segmentation is not None:
        raise BreathVLError("--mesh and --segmentation are two inputs; give one")
    built = build_named_map(mesh=args.mesh, segmentation=args.segmentation,
                            centerlines=args.centerlines or (), orientation=args.orientation,
                            scale=args.scale, spacing=args.spacing)
    out = write_built_map(args.out, built)
    s = built.naming.summary()
    n = built.naming
    print(f"{out}: {len(built.amap.tree)} branches, {len(built.amap.mesh.faces)} triangles; "
          f"orientation {n.orientation} ({n.orientation_source}, "
          f"confidence {n.orientation_confidence:.2f}); main {s.main[0]}/{s.main[1]}, "
          f"lobar {s.lobar[0]}/{s.lobar[1]}, segmental {s.segmental[0]}/{s.segmental[1]}, "
          f"{len(n.ambiguous)} ambiguous")
    for w in n.warnings:
        print(f"warning: {w}")
    print(f"check the names: open {out / 'map.html'}")
    return 0


def _cmd_map_check(args: argparse.Namespace) -> int:
    from breathvl.airway.validation import check_map_files

    problems = check_map_files(args.mesh, args.centerline)
    for p in problems:
        print(p)
    if problems:
        return 2
    print(f"{args.mesh} and {args.centerline}: no problems found")
    return 0


def _cmd_map_repair(args: argparse.Namespace) -> int:
    from breathvl.airway.validation import repair_mesh_file

    for line in repair_mesh_file(args.mesh, args.out, scale=args.scale):
        print(line)
    return 0


def _cmd_map_from_polylines(args: argparse.Namespace) -> int:
    from breathvl.airway.polylines import map_from_polylines

    amap = map_from_polylines(args.mesh, args.polylines, args.out, args.orientation)
    leaves = sum(1 for b in amap.tree if not b.children)
    print(f"{len(amap.tree)} branches ({leaves} leaves) -> {args.out}")
    return 0


# ---- eval / report -----------------------------------------------------------------
def _add_eval(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    # EVAL-COMMANDS (owned by the evaluation helper; parsing only, work in breathvl.evaluation)
    ev = sub.add_parser(
        "eval", help="metrics of a result folder against its case (ATE, SR, branch, landmarks)",
        description="Print the metrics table and write metrics.json (into --out, default the "
                    "result folder); with --report also write report.html there.")
    ev.add_argument("--case", type=Path, required=True, help="case folder (ground truth)")
    ev.add_argument("--result", type=Path, required=True,
                    help="result folder (poses.tum, frames.jsonl)")
    ev.add_argument("--out", type=Path, default=None,
                    help="folder for metrics.json (and report.html); default the result folder")
    ev.add_argument("--report", action="store_true", help="also write report.html")
    ev.set_defaults(func=_cmd_eval)

    rep = sub.add_parser(
        "report", help="HTML report of a case (ground truth only) or of a result",
        description="Write a self-contained HTML page: trajectory over the airway, errors, "
                    "branch and degradation timelines, sample frames.")
    rep.add_argument("--case", type=Path, required=True, help="case folder")
    rep.add_argument("--result", type=Path, default=None,
                     help="result folder; without it the page shows the ground truth only")
    rep.add_argument("--out", type=Path, required=True, help="output .html file")
    rep.set_defaults(func=_cmd_report)


def _cmd_eval(args: argparse.Namespace) -> int:
    from breathvl.evaluation.evaluate import evaluate_folders, format_metrics_table

    metrics = evaluate_folders(args.case, args.result, args.out)
    out = args.out if args.out is not None else args.result
    print(format_metrics_table(metrics))
    print(f"metrics -> {out / 'metrics.json'}")
    if args.report:
        from breathvl.evaluation.report import write_report
        from breathvl.io.case import read_case, read_result

        path = write_report(read_case(args.case), read_result(args.result), metrics,
                            out / "report.html")
        print(f"report -> {path}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from breathvl.evaluation.evaluate import evaluate
    from breathvl.evaluation.report import write_case_report, write_report
    from breathvl.io.case import read_case, read_result

    case = read_case(args.case)
    if args.result is None:
        path = write_case_report(case, args.out)
    else:
        result = read_result(args.result)
        path = write_report(case, result, evaluate(case, result), args.out)
    print(f"report -> {path}")
    return 0


def _add_track_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--live", action="store_true",
                   help="run the semantic loop in its own thread (latest frame wins; not "
                        "reproducible); default: replay, deterministic")
    p.add_argument("--every", type=int, default=None,
                   help="replay: request a proposal every N frames (default: the paper's "
                        "240 ms at the case's fps; semantic-only: every frame)")
    p.add_argument("--delay", type=int, default=None,
                   help="replay: a proposal arrives N frames after its frame (default as --every)")
    p.add_argument("--backend", default="atlas", help="semantic backend (default atlas)")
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
    p.add_argument("--optimizer", choices=["powell", "batched"], default="powell",
                   help="FAM optimizer (default powell, as in the paper)")
    p.add_argument("--max-evaluations", type=int, default=60,
                   help="cost evaluations per frame (default 60)")
    p.add_argument("--render-width", type=int, default=24,
                   help="registration depth grid width, px (default 24)")
    p.add_argument("--frames", type=int, default=None, help="track only the first N frames")


def _track_options(args: argparse.Namespace, method: str) -> TrackOptions:
    from breathvl.tracking.run import TrackOptions
    from breathvl.tracking.tracker import TrackerSettings

    # --base-url / --model (track only): the openai backend's server, else BREATHVL_VLM_*
    vlm = {k: v for k in ("base_url", "model") if (v := getattr(args, k, None)) is not None}
    if vlm and args.backend != "openai":
        raise BreathVLError("--base-url and --model are options of --backend openai")
    return TrackOptions(
        method=method, live=args.live, every=args.every, delay=args.delay,
        backend=args.backend, backend_options=vlm,
        depth_backend=args.depth_backend, depth_model=args.depth_model,
        landmark_model=args.landmark_model,
        providers=args.providers.split(",") if args.providers else None,
        optimizer=args.optimizer, max_evaluations=args.max_evaluations,
        settings=TrackerSettings(render_width=args.render_width,
                                 use_motion_context=not args.no_motion_context),
        frames=args.frames)


def _add_track(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from breathvl.tracking.methods import METHODS

    tr = sub.add_parser(
        "track", help="track a case's video: poses.tum, frames.jsonl, metrics.json",
        description="Track the video of a case folder with one method. Reads camera.json, "
                    "airway.ply, centerline.json and video.mp4 only; when the case has "
                    "ground truth, metrics.json is written too.")
    tr.add_argument("--case", type=Path, required=True, help="case folder")
    tr.add_argument("--method", choices=list(METHODS), default="breath-vl",
                    help="tracking method (default breath-vl)")
    tr.add_argument("--out", type=Path, required=True, help="result folder")
    _add_track_options(tr)
    tr.add_argument("--base-url", default=None,
                    help="--backend openai: the model server's API root, e.g. "
                         "http://127.0.0.1:8000/v1 (default BREATHVL_VLM_BASE_URL)")
    tr.add_argument("--model", default=None,
                    help="--backend openai: the served model name (default BREATHVL_VLM_MODEL)")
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
    from breathvl.evaluation.evaluate import format_metrics_table
    from breathvl.tracking.run import track_case

    s = track_case(args.case, args.out, _track_options(args, args.method), progress=True)
    t = s.timing_ms
    stages = ", ".join(f"{k} {v['p50']:.1f}/{v['p95']:.1f}" for k, v in t.items())
    print(f"{s.method}: {s.frames} frames at {s.fps:.1f} frames/s; semantic init on "
          f"{s.semantic_valid} of {s.proposals} proposals; {s.held} held")
    print(f"timing ms p50/p95: {stages}")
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


# ---- vqa ---------------------------------------------------------------------------
def _add_vqa(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    # VQA-COMMANDS (owned by the VQA helper; parsing only, work in breathvl.vqa)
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
                    help="semantic backend: atlas or openai (default atlas)")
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
    if options and args.backend != "openai":
        raise BreathVLError("--base-url, --model and --prompt are options of --backend openai")
    evaluate_backend(args.cases, args.backend, args.out, options, every=args.every,
                     frames=args.frames, progress=True)
    print((args.out / "semantic.md").read_text())
    print(f"semantic metrics -> {args.out / 'semantic.json'}")
    return 0


# ---- perception --------------------------------------------------------------------
def _add_perception(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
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
    from breathvl.perception.evaluation import evaluate_perception, parse_providers

    evaluate_perception(args.cases, args.out, depth_model=args.depth_model,
                        landmark_model=args.landmark_model, shipped=not args.no_shipped,
                        frames=args.frames, providers=parse_providers(args.providers),
                        progress=True)
    print((args.out / "perception.md").read_text())
    print(f"perception metrics -> {args.out / 'perception.json'}")
    return 0


# ---- models ------------------------------------------------------------------------
def _add_models(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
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
    from dataclasses import replace

    from breathvl.training.cases import default_plan

    cfg = ModelsSettings(plan=default_plan(real=not args.no_real))
    if args.depth_epochs is not None:
        cfg = replace(cfg, depth=replace(cfg.depth, epochs=args.depth_epochs))
    if args.landmark_epochs is not None:
        cfg = replace(cfg, landmarks=replace(cfg.landmarks, epochs=args.landmark_epochs))
    summary = build_models(args.out, args.ship, cfg)
    print(f"models in {summary['total_s']:.0f} s: " + ", ".join(
        f"{k} {v:.0f} s" for k, v in summary["timing_s"].items()))
    for p in summary["shipped"]:
        print(f"shipped -> {p}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="breathvl",
        description="BREATH-VL navigator: 6-DoF bronchoscope localization in CT coordinates. "
                    "Generate phantom cases, check airway maps, evaluate trajectories.")
    parser.add_argument("--version", action="version", version=f"breathvl {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_sim(sub)
    _add_map(sub)
    _add_eval(sub)
    _add_track(sub)
    _add_vqa(sub)
    _add_perception(sub)
    _add_models(sub)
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


if __name__ == "__main__":
    sys.exit(main())
