"""The ``breathvl camera`` commands (a real scope's optics from its own video) and
``breathvl perceive`` (perception alone on a video, for QA)."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from breathvl.errors import InvalidCase

if TYPE_CHECKING:
    from breathvl.io.optics import ScopeOptics

#: What ``camera calibrate`` does not estimate yet, and why (written to camera.json).
NOT_ESTIMATED = {
    "response": "the camera response (gamma, tone curve) is not estimated: from "
                "brightness alone it is known only up to a power (a gamma curve maps "
                "exposure ratios to ratios), and with the fall-off only the ratio "
                "gamma / fall-off enters relative depth, which needs a metric cue (a "
                "known advance, or frames registered to the CT); the shading depth "
                "keeps its renderer-fitted gamma",
    "falloff": "the light's fall-off exponent is not estimated (see response: it is "
               "tied to the gamma); the shading depth keeps its renderer-fitted "
               "response (SHADING_RESPONSE)",
}


def _crop(text: str) -> tuple[int, int, int, int]:
    """argparse type of --crop."""
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--crop takes X,Y,WIDTH,HEIGHT px, got {text!r}"
                                         ) from None
    return x, y, w, h


def _frames(text: str) -> list[int]:
    """argparse type of --frames."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames takes comma-separated frame indices, "
                                         f"got {text!r}") from None


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    ca = sub.add_parser("camera", help="a real scope's optics estimated from its own video")
    csub = ca.add_subparsers(dest="camera_command", required=True, metavar="COMMAND")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--video", type=Path, required=True, help="the scope's video")
    common.add_argument("--camera", type=Path, default=None,
                        help="camera.json to start from (its K, size, fps and optics are "
                             "kept); default --out when it exists")
    common.add_argument("--crop", type=_crop, default=None, metavar="X,Y,W,H",
                        help="the scope's view inside the recording, px (a side-by-side "
                             "video); default the camera's crop, else the whole frame")
    common.add_argument("--out", type=Path, required=True,
                        help="camera.json to write (the optics block is replaced)")
    fov = csub.add_parser(
        "fov", parents=[common], help="the field of view: the pixels dark and still in "
                                      "every frame are outside",
        description="Estimate the scope's field of view from its video (pixels dark in "
                    "every frame that never change are outside it) and write it as the "
                    "optics block's fov: full, circle or polygon, px of the cropped frame.")
    fov.set_defaults(func=_cmd_fov)
    cal = csub.add_parser(
        "calibrate", parents=[common],
        help="field of view and vignetting from the video (what it cannot estimate, it "
             "says)",
        description="Estimate from the scope's video its field of view (unless the camera "
                    "has one) and its vignetting profile (per-pixel 90th percentile over "
                    "frames of the red channel normalized per frame, median per ring, "
                    "non-increasing outwards), and write them as camera.json's optics. "
                    "The camera response and the light's fall-off are not estimated by "
                    "this version: the optics block's not_estimated says so.")
    cal.add_argument("--max-frames", type=int, default=400,
                     help="frames used, evenly spaced over the video (default 400)")
    cal.set_defaults(func=_cmd_calibrate)

    pe = sub.add_parser(
        "perceive", help="lumens (and shading depth) of a video's frames, for QA",
        description="Run the lumen detector with the scope's optics (camera.json's crop, "
                    "field of view and vignetting) over a video. Writes OUT/lumens.jsonl "
                    "(one line per processed frame: {frame, lumens: [{x, y, area, level, "
                    "track_id, parent_id}]}, px of the scope's view, origin top-left), "
                    "OUT/contact_sheet.png (frames with lumens and field of view, shading "
                    "depth, the red channel the detector reads) and OUT/perceive.json.")
    pe.add_argument("--video", type=Path, required=True, help="the video")
    pe.add_argument("--camera", type=Path, default=None,
                    help="camera.json with the scope's optics and, optionally, its K")
    pe.add_argument("--frames", type=_frames, default=None, metavar="I,J,...",
                    help="frame indices to process (default every frame, with a progress "
                         "bar)")
    pe.add_argument("--sheet-frames", type=int, default=12,
                    help="frames on the contact sheet (default 12)")
    pe.add_argument("--out", type=Path, required=True, help="output folder")
    pe.set_defaults(func=_cmd_perceive)


def _optics_and_base(args: argparse.Namespace) -> tuple[ScopeOptics, Path | None]:
    """The optics to start from (a new --crop drops the field of view and vignetting
    measured on another crop) and the camera.json whose other fields are kept."""
    from breathvl.io.optics import ScopeOptics, read_optics

    base = args.camera if args.camera is not None else (
        args.out if args.out.is_file() else None)
    optics = read_optics(base) if base is not None else ScopeOptics()
    if args.crop is not None:
        optics = ScopeOptics(crop=args.crop)
    return optics, base


def _cmd_fov(args: argparse.Namespace) -> int:
    from breathvl.io.optics import write_optics
    from breathvl.perception.optics import cropped_frames, estimate_fov

    optics, base = _optics_and_base(args)
    fov, figures = estimate_fov(cropped_frames(args.video, optics))
    write_optics(args.out, replace(optics, fov=fov), base)
    print(json.dumps({"fov": fov.to_dict(), **figures}))
    print(f"field of view -> {args.out}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from breathvl.io.optics import write_optics
    from breathvl.io.video import count_frames
    from breathvl.perception.optics import calibrate_from_video

    if args.max_frames < 10:
        raise InvalidCase(f"--max-frames must be at least 10, got {args.max_frames}")
    optics, base = _optics_and_base(args)
    every = max(1, count_frames(args.video) // args.max_frames)
    optics, figures = calibrate_from_video(args.video, optics, every)
    assert optics.fov is not None and optics.vignetting is not None
    write_optics(args.out, replace(optics, not_estimated=dict(NOT_ESTIMATED)), base)
    print(json.dumps({"fov": optics.fov.to_dict(), **figures,
                      "vignetting": optics.vignetting.to_dict(),
                      "not_estimated": NOT_ESTIMATED}))
    print(f"optics -> {args.out}")
    return 0


def _cmd_perceive(args: argparse.Namespace) -> int:
    from breathvl.geometry import Intrinsics
    from breathvl.io.optics import ScopeOptics, read_optics
    from breathvl.perception.perceive import perceive_video
    from breathvl.progress import progress_bar

    optics, intrinsics = ScopeOptics(), None
    if args.camera is not None:
        optics = read_optics(args.camera)
        d = json.loads(args.camera.read_text())
        if "K" in d:
            try:
                intrinsics = Intrinsics.from_dict(d)
            except (KeyError, TypeError, ValueError) as e:
                raise InvalidCase(f"{args.camera}: invalid camera matrix: {e}") from None
    frames = args.frames
    bar = progress_bar(desc="perceive", unit="frame", disable=frames is not None)

    def tick(done: int, total: int) -> None:
        bar.total = total
        bar.update(1)

    try:
        res = perceive_video(args.video, args.out, optics=optics, intrinsics=intrinsics,
                             frames=frames, sheet_frames=args.sheet_frames, progress=tick)
    finally:
        bar.close()
    print(f"{res.frames} frames: lumens -> {res.lumens_jsonl}; contact sheet -> "
          f"{res.contact_sheet}")
    return 0
