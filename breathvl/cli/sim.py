"""The ``breathvl sim`` commands: phantom airways and synthetic cases."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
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
    case.add_argument("--scope", choices=["renderer", "varied"], default="renderer",
                      help="renderer: the frames as rendered (default); varied: a scope look "
                      "drawn from --seed (field-of-view mask, vignetting, white balance and "
                      "gain, highlights, mucus films, contrast, blur, JPEG) applied to every "
                      "frame and written to case.json; labels skip landmarks outside the mask")
    case.add_argument("--divergence", choices=["none", "breathing", "static", "both"],
                      default="none",
                      help="none: render through the map (default); static: through a body "
                      "warped a few mm from it (as between a breath-hold CT and the "
                      "procedure); breathing: a body moving with a 3.5-4.5 s breathing "
                      "cycle; both: the two. Map, poses and labels stay in the CT frame; "
                      "the warp is written to case.json")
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
                            focal=args.focal, write_depth=args.depth, scope=args.scope,
                            divergence=args.divergence)
    summary = generate_case(args.out, settings, mesh=args.mesh, centerline=args.centerline,
                            progress=True)
    print(summary)
    return 0

