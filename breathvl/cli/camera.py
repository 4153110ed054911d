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


def _board(text: str) -> tuple[int, int]:
    """argparse type of --board."""
    from breathvl.perception.checkerboard import parse_board

    try:
        return parse_board(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    ca = sub.add_parser("camera", help="a real scope's camera and optics: K from a "
                                       "checkerboard, the optics from its own video")
    csub = ca.add_subparsers(dest="camera_command", required=True, metavar="COMMAND")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--camera", type=Path, default=None,
                        help="camera.json to start from (its K, size, fps and optics are "
                             "kept); default --out when it exists")
    common.add_argument("--crop", type=_crop, default=None, metavar="X,Y,W,H",
                        help="the scope's view inside the recording, px (a side-by-side "
                             "video); default the camera's crop, else the whole frame")
    target = common.add_mutually_exclusive_group(required=True)
    target.add_argument("--out", type=Path,
                        help="camera.json to write (what is estimated replaces its "
                             "fields; the rest of --camera, or of --out itself, is kept)")
    target.add_argument("--into", type=Path, metavar="CAMERA_JSON",
                        help="an existing camera.json (a case's) to merge the result into, "
                             "keeping its other fields: --camera F --out F")
    fov = csub.add_parser(
        "fov", parents=[common], help="the field of view: the pixels dark and still in "
                                      "every frame are outside",
        description="Estimate the scope's field of view from its video (pixels dark in "
                    "every frame that never change are outside it) and write it as the "
                    "optics block's fov: full, circle or polygon, px of the cropped frame.")
    fov.add_argument("--video", type=Path, required=True, help="the scope's video")
    fov.set_defaults(func=_cmd_fov)
    cal = csub.add_parser(
        "calibrate", parents=[common],
        help="K and distortion from checkerboard views; field of view and vignetting "
             "from the scope's video (what it cannot estimate, it says)",
        description="With --checkerboard: find the board in each view (OpenCV "
                    "findChessboardCorners, cornerSubPix) and calibrate (calibrateCamera: "
                    "K, the 5 distortion coefficients) the scope's view, and write K, "
                    "distortion, width, height and fps into camera.json. With --video: "
                    "estimate from the scope's video its field of view (unless the camera "
                    "has one) and its vignetting profile (per-pixel 90th percentile over "
                    "frames of the red channel normalized per frame, median per ring, "
                    "non-increasing outwards), and write them as camera.json's optics. "
                    "The camera response and the light's fall-off are not estimated by "
                    "this version: the optics block's not_estimated says so. Both may be "
                    "given at once.")
    cal.add_argument("--video", type=Path, default=None,
                     help="the scope's video, for the optics (field of view, vignetting)")
    cal.add_argument("--checkerboard", type=Path, default=None, metavar="IMAGES_OR_VIDEO",
                     help="a folder of images, or a video, of a printed checkerboard seen "
                          "by the scope at several distances and tilts, for K and the "
                          "distortion (cut to the crop unless a view already has its size)")
    cal.add_argument("--board", type=_board, default=(9, 6), metavar="COLSxROWS",
                     help="the checkerboard's inner corners (default 9x6, OpenCV's sample "
                          "board of 10x7 squares)")
    cal.add_argument("--fps", type=float, default=None,
                     help="the scope's frame rate for camera.json (default: --video's, "
                          "else the camera's, else a --checkerboard video's)")
    cal.add_argument("--max-frames", type=int, default=400,
                     help="frames used, evenly spaced over the video (default 400; also "
                          "the views looked at in a --checkerboard video)")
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


def _target(args: argparse.Namespace) -> None:
    """``--into F``: ``--camera F --out F`` (F must exist)."""
    if args.into is None:
        return
    if args.camera is not None:
        raise InvalidCase("--into F is --camera F --out F: give --camera with --out, not "
                          "with --into")
    if not args.into.is_file():
        raise InvalidCase(f"--into {args.into}: no such camera.json (use --out to write a "
                          f"new one)")
    args.camera = args.out = args.into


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

    _target(args)
    optics, base = _optics_and_base(args)
    fov, figures = estimate_fov(cropped_frames(args.video, optics))
    write_optics(args.out, replace(optics, fov=fov), base)
    print(json.dumps({"fov": fov.to_dict(), **figures}))
    print(f"field of view -> {args.out}")
    return 0


def _scope_fps(args: argparse.Namespace, base: Path | None) -> float:
    """camera.json's fps: --fps, else --video's, else the camera's, else a
    --checkerboard video's."""
    from breathvl.io.video import video_fps

    if args.fps is not None:
        if not args.fps > 0:
            raise InvalidCase(f"--fps must be positive, got {args.fps}")
        return float(args.fps)
    if args.video is not None and (fps := video_fps(args.video)) > 0:
        return fps
    if base is not None:
        d = json.loads(base.read_text())
        if isinstance(d, dict) and isinstance(d.get("fps"), int | float) and d["fps"] > 0:
            return float(d["fps"])
    if args.checkerboard.is_file() and (fps := video_fps(args.checkerboard)) > 0:
        return fps
    raise InvalidCase("camera.json needs the scope's frame rate: give --fps (or --video, "
                      "or a --camera that has one)")


def _cmd_checkerboard(args: argparse.Namespace) -> None:
    from breathvl.io.case import update_camera
    from breathvl.io.video import count_frames
    from breathvl.perception.checkerboard import calibrate_checkerboard, checkerboard_views

    optics, base = _optics_and_base(args)
    source: Path = args.checkerboard
    every = max(1, count_frames(source) // args.max_frames) if source.is_file() else 1
    cal = calibrate_checkerboard(checkerboard_views(source, optics, every), args.board)
    update_camera(args.out, cal.intrinsics, _scope_fps(args, base), base)
    if args.crop is not None:  # the crop the views were cut to goes with the camera
        from breathvl.io.optics import write_optics

        write_optics(args.out, optics)
    print(json.dumps(cal.to_dict()))
    print(f"K from {cal.views_used} checkerboard views ({cal.views_found} of "
          f"{cal.views_total} with the board), reprojection rms {cal.rms_px:.3f} px -> "
          f"{args.out}")


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from breathvl.io.optics import write_optics
    from breathvl.io.video import count_frames
    from breathvl.perception.optics import calibrate_from_video

    if args.max_frames < 10:
        raise InvalidCase(f"--max-frames must be at least 10, got {args.max_frames}")
    if args.video is None and args.checkerboard is None:
        raise InvalidCase("camera calibrate needs --checkerboard (K, distortion), --video "
                          "(field of view, vignetting), or both")
    _target(args)
    if args.checkerboard is not None:
        _cmd_checkerboard(args)
        if args.video is None:
            return 0
        args.camera, args.crop = args.out, None  # the optics go beside the new K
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
