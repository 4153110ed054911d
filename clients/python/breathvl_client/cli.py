"""The ``breathvl-client`` command: argument parsing and output, nothing else.

::

    breathvl-client [--gateway HOST:PORT] [--rest URL] [--token T] [--tls | --tls-ca F]
        patients upload --id P (--mesh M --centerline C | --blob F)
        patients list | show P | delete P
        track --patient P --video V --camera C --out DIR [--method M] [--fast]
              [--format jpeg|png|raw] [--schedule live|replay] [--frames N]
              [--start-branch NAME [--start-depth P]]
              [--record]
        jobs submit (--patient P --video V --camera C [--poses-gt F] [--labels F]
              | --recording DIR) [--method M]
        jobs status ID | wait ID | fetch ID --out DIR
        recordings list | fetch ID --out DIR | delete ID
        replay --recording DIR [--out DIR]

The connection options may come before or after the subcommand. Errors are one line
on stderr; exit code 2 for bad input and refused requests (4xx), 1 for server and
transport failures; a stdout closed by its reader (``... | head``) ends the command
quietly with 141 (128 + SIGPIPE, as a shell reports it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from collections.abc import Iterator, Sequence
from itertools import chain, islice
from pathlib import Path
from typing import Any

from breathvl_client import __version__
from breathvl_client.errors import ClientError, UsageError

PATIENT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
METHODS = ("navigator", "breath-vl", "fam", "depth-reg", "breath-vl-depth", "semantic-only")
"""The gateway's tracking methods: ``navigator`` (the default, the shipped tracker)
and the paper's five (``breath-vl`` is its method)."""


def patient_id(value: str) -> str:
    if not PATIENT_ID.match(value):
        raise argparse.ArgumentTypeError(
            f"invalid patient id {value!r}: letters, digits, '_' and '-', at most 64, "
            "starting with a letter or digit")
    return value


def existing_file(value: str) -> Path:
    p = Path(value)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{value}: no such file")
    return p


def positive_int(value: str) -> int:
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a whole number") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def unit_interval(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {value}")
    return v


# -- parser ------------------------------------------------------------------------
def _connection_options(p: argparse.ArgumentParser, suppress: bool) -> None:
    """The connection options; on subparsers with SUPPRESS defaults, so that a value
    given before the subcommand is not overwritten by an absent one after it."""
    d = argparse.SUPPRESS if suppress else None
    g = p.add_argument_group("connection")
    g.add_argument("--gateway", metavar="HOST:PORT", default=d,
                   help="gateway gRPC address (default $BREATHVL_GATEWAY, else "
                        "127.0.0.1:$BREATHVL_GRPC_PORT as `make up` uses it, else "
                        "127.0.0.1:50051)")
    g.add_argument("--rest", metavar="URL", default=d,
                   help="REST base URL (default $BREATHVL_REST, else "
                        "http://127.0.0.1:$BREATHVL_REST_PORT as `make up` uses it, else "
                        "http://127.0.0.1:8080)")
    g.add_argument("--token", default=d,
                   help="API token (default $BREATHVL_API_TOKEN, else the file in "
                        "$BREATHVL_API_TOKEN_FILE, else out/stack/api-token, what `make up` "
                        "writes, in the working folder or the nearest parent that has one, "
                        "else in the checkout this client runs from)")
    g.add_argument("--tls", action="store_true", default=d,
                   help="TLS for gRPC and REST, verified against the system's roots")
    g.add_argument("--tls-ca", metavar="FILE", type=Path, default=d,
                   help="TLS for gRPC and REST, verified against this CA (PEM)")
    g.add_argument("--no-progress", action="store_true", default=d,
                   help="no progress bar")
    g.add_argument("--json", action="store_true", default=d,
                   help="print the server's answers as JSON")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="breathvl-client",
        description="Client of the BREATH-VL navigator stack: stream a video through the "
                    "gateway's Track stream, manage airway maps and QA jobs over REST.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    _connection_options(parser, suppress=False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def leaf(group: Any, name: str, help_: str, description: str | None = None
             ) -> argparse.ArgumentParser:
        p: argparse.ArgumentParser = group.add_parser(name, help=help_,
                                                      description=description or help_)
        _connection_options(p, suppress=True)
        return p

    # patients
    pat = sub.add_parser("patients", help="airway maps of patients (REST)")
    pat_sub = pat.add_subparsers(dest="action", required=True, metavar="ACTION")
    up = leaf(pat_sub, "upload", "upload (a new version of) a patient's airway map",
              "Upload a mesh and its centerline.json (or a map blob); the gateway "
              "validates it and stores a new version.")
    up.add_argument("--id", dest="patient", type=patient_id, required=True, help="patient id")
    up.add_argument("--mesh", type=existing_file, help="airway mesh (PLY, STL, OBJ, VTK, ...)")
    up.add_argument("--centerline", type=existing_file, help="centerline.json")
    up.add_argument("--blob", type=existing_file, help="a map blob instead of mesh + centerline")
    up.add_argument("--no-wait", action="store_true",
                    help="return once the map is stored; by default wait until its caches "
                         "(the semantic atlas of every camera the stack knows) are built, so "
                         "that a session opened next gets proposals from its first frames")
    up.add_argument("--wait-timeout", type=float, default=120.0, metavar="S",
                    help="wait at most S seconds for the caches (default 120)")
    up.set_defaults(func=cmd_patients_upload)
    ls = leaf(pat_sub, "list", "list the patients with a map")
    ls.set_defaults(func=cmd_patients_list)
    for name, func, what in (("show", cmd_patients_show, "a patient's map info"),
                             ("delete", cmd_patients_delete, "delete a patient's maps")):
        p = leaf(pat_sub, name, what)
        p.add_argument("patient", type=patient_id, help="patient id")
        p.set_defaults(func=func)

    # track
    tr = leaf(sub, "track", "stream a video through the gateway's Track stream",
              "Stream a video through Track at its own frame rate (or as fast as the "
              "gateway answers with --fast) and write poses.tum, frames.jsonl and "
              "track.json as `breathvl track` does.")
    tr.add_argument("--patient", type=patient_id, required=True, help="patient id")
    tr.add_argument("--video", type=existing_file, required=True, help="video (mp4)")
    tr.add_argument("--camera", type=existing_file, required=True,
                    help="camera.json of the case (K, distortion, width, height, fps; "
                         "a real scope's optics block is sent and applied)")
    tr.add_argument("--out", type=Path, required=True, help="result folder")
    tr.add_argument("--method", choices=METHODS, default="navigator",
                    help="tracking method (default navigator, the shipped tracker; "
                         "breath-vl is the paper's method)")
    tr.add_argument("--fast", action="store_true",
                    help="send as fast as the gateway answers (at most --max-pending "
                         "frames in flight) instead of at the video's frame rate")
    tr.add_argument("--format", dest="image_format", choices=("jpeg", "png", "raw"),
                    default="jpeg", help="frame encoding on the wire (default jpeg)")
    tr.add_argument("--schedule", choices=("live", "replay"), default="live",
                    help="semantic schedule: live (default) or replay (deterministic; "
                         "with --fast every frame is tracked, as by `breathvl track`)")
    tr.add_argument("--frames", type=positive_int, default=None,
                    help="stream only the first N frames")
    tr.add_argument("--map-version", type=int, default=0, help="map version (default latest)")
    tr.add_argument("--max-pending", type=positive_int, default=4,
                    help="the session's back-pressure bound; with --fast also the frames "
                         "in flight (default 4)")
    tr.add_argument("--start-branch", metavar="NAME", default=None,
                    help="where the scope is at the first frame, when known: a branch of "
                         "the patient's map (default: the method finds it)")
    tr.add_argument("--start-depth", metavar="P", type=unit_interval, default=None,
                    help="with --start-branch: the insertion depth along it, in [0, 1] "
                         "(default 0)")
    tr.add_argument("--no-resume", dest="resume", action="store_false",
                    help="do not resume the session when the stream breaks (default: "
                         "reconnect with backoff and resume it from the gateway's "
                         "checkpoint, sending again the frames after it)")
    tr.add_argument("--resume-timeout", metavar="S", type=float, default=60.0,
                    help="give up resuming after S seconds without success (default 60)")
    tr.add_argument("--igtl", metavar="HOST:PORT", default=None,
                    help="also send every pose over OpenIGTLink to this server (3D Slicer's "
                         "OpenIGTLinkIF listens on port 18944): TRANSFORM 'Scope' "
                         "(camera-to-RAS, mm; an LPS map's poses are converted), TRANSFORM "
                         "'ScopeCamera' (the same pose as SlicerIGT's Viewpoint wants it: "
                         "y up, looking along -z) and STRING 'Branch'; tracking never "
                         "waits for it, and it reconnects with backoff")
    tr.add_argument("--record", action="store_true",
                    help="ask the gateway to record the session (the frames as sent, the "
                         "poses, the proposals and the settings, within its disk quota): "
                         "see `recordings` and `replay`")
    tr.set_defaults(func=cmd_track)

    # recordings
    rec = sub.add_parser("recordings", help="recorded Track sessions on the gateway (REST)")
    rec_sub = rec.add_subparsers(dest="action", required=True, metavar="ACTION")
    rl = leaf(rec_sub, "list", "list the recordings (prints JSON)")
    rl.set_defaults(func=cmd_recordings_list)
    rf = leaf(rec_sub, "fetch", "download a recording into a folder",
              "Download a recording and write its files into --out: a case folder "
              "(airway.ply, centerline.json, camera.json, video.mp4) plus the results "
              "(poses.tum, frames.jsonl, proposals.jsonl, track.json), frames.bin and "
              "recording.json.")
    rf.add_argument("recording_id", metavar="ID", help="recording id")
    rf.add_argument("--out", type=Path, required=True, help="folder for the files")
    rf.set_defaults(func=cmd_recordings_fetch)
    rd = leaf(rec_sub, "delete", "delete a recording on the gateway")
    rd.add_argument("recording_id", metavar="ID", help="recording id")
    rd.set_defaults(func=cmd_recordings_delete)

    # replay
    rp = leaf(sub, "replay", "stream a recording through Track again",
              "Send a fetched recording's frames (frames.bin, as recorded) through Track "
              "with the recorded settings (method, schedule, camera, fps, options, map "
              "version), as fast as the gateway answers, write the result folder and "
              "report the largest pose difference to the recording's poses.tum (none "
              "with the replay schedule; with the live schedule the proposals depend "
              "on timing, so the poses are not expected to match).")
    rp.add_argument("--recording", type=Path, required=True, metavar="DIR",
                    help="the recording folder (recordings fetch)")
    rp.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="result folder (default DIR/replay)")
    rp.add_argument("--max-pending", type=positive_int, default=4, metavar="N",
                    help="frames in flight at most (default 4)")
    rp.set_defaults(func=cmd_replay)

    # jobs
    jobs = sub.add_parser("jobs", help="QA jobs: track a recorded video on the workers (REST)")
    jobs_sub = jobs.add_subparsers(dest="action", required=True, metavar="ACTION")
    sb = leaf(jobs_sub, "submit", "queue a job (prints its id)")
    sb.add_argument("--patient", type=patient_id, help="patient id")
    sb.add_argument("--video", type=existing_file, help="video (mp4)")
    sb.add_argument("--camera", type=existing_file, help="camera.json")
    sb.add_argument("--recording", type=Path, metavar="DIR", default=None,
                    help="a fetched recording instead of --patient, --video and --camera: "
                         "its video.mp4 and camera.json, its patient, method and map "
                         "version")
    sb.add_argument("--poses-gt", type=existing_file, help="ground truth poses_gt.tum")
    sb.add_argument("--labels", type=existing_file, help="ground truth labels.jsonl")
    sb.add_argument("--method", choices=METHODS, default=None, help="tracking method")
    sb.add_argument("--map-version", type=int, default=None, help="map version")
    sb.set_defaults(func=cmd_jobs_submit)
    st = leaf(jobs_sub, "status", "a job's status and progress")
    st.add_argument("job_id", help="job id")
    st.set_defaults(func=cmd_jobs_status)
    wt = leaf(jobs_sub, "wait", "poll a job until it is finished or failed")
    wt.add_argument("job_id", help="job id")
    wt.add_argument("--interval", type=float, default=1.0, help="s between polls (default 1)")
    wt.add_argument("--timeout", type=float, default=None, help="give up after this many s")
    wt.set_defaults(func=cmd_jobs_wait)
    fe = leaf(jobs_sub, "fetch", "download every result file of a job")
    fe.add_argument("job_id", help="job id")
    fe.add_argument("--out", type=Path, required=True, help="folder for the files")
    fe.set_defaults(func=cmd_jobs_fetch)
    return parser


# -- connection --------------------------------------------------------------------
def _tls(args: argparse.Namespace) -> Any:
    from breathvl_client.connection import Tls

    return Tls.from_options(bool(args.tls), args.tls_ca)


def _rest(args: argparse.Namespace) -> Any:
    from breathvl_client.connection import (
        default_rest,
        resolve_token,
        rest_base_url,
        rest_verify,
    )
    from breathvl_client.rest import RestClient

    tls = _tls(args)
    return RestClient(rest_base_url(args.rest or default_rest(), tls),
                      resolve_token(args.token), verify=rest_verify(tls))


def _print(args: argparse.Namespace, body: Any, text: str | None = None) -> None:
    if args.json or text is None:
        print(json.dumps(body, indent=2))
    else:
        print(text)


# -- patients ----------------------------------------------------------------------
def cmd_patients_upload(args: argparse.Namespace) -> int:
    if args.blob is None and (args.mesh is None or args.centerline is None):
        raise UsageError("patients upload needs --mesh and --centerline, or --blob")
    if args.blob is not None and (args.mesh is not None or args.centerline is not None):
        raise UsageError("patients upload takes --blob or --mesh + --centerline, not both")
    with _rest(args) as api:
        info = api.upload_map(args.patient, args.mesh, args.centerline, args.blob)
        version = info.get("version") if isinstance(info, dict) else None
        text = f"patient {args.patient}: map version {version} stored"
        if not args.no_wait and isinstance(version, int):
            t0 = time.monotonic()
            state = api.wait_map_caches(args.patient, version, args.wait_timeout)
            info = {**info, "caches": state}
            late = (f"; its caches not built after {args.wait_timeout:g} s ({state}: a "
                    "session opened now waits for its semantic atlas)")
            text += {"done": f"; its caches built ({time.monotonic() - t0:.1f} s)",
                     "building": late, "queued": late,
                     "none": "; no cache job runs (no live worker: the vlm service renders "
                             "the semantic atlas when the first session opens)"}.get(state, late)
    _print(args, info, text)
    return 0


def _patient_rows(body: Any) -> list[Any]:
    if isinstance(body, dict):
        for key in ("patients", "items"):
            if isinstance(body.get(key), list):
                return list(body[key])
    return list(body) if isinstance(body, list) else []


def cmd_patients_list(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        body = api.list_patients()
    rows = _patient_rows(body)
    lines = []
    for r in rows:
        if isinstance(r, dict):
            pid = r.get("patient_id", "?")
            extra = {k: v for k, v in r.items() if k in ("version", "versions", "branches")}
            lines.append(f"{pid}  " + "  ".join(f"{k} {v}" for k, v in extra.items()))
        else:
            lines.append(str(r))
    _print(args, body, "\n".join(lines) if lines else "no patients")
    return 0


def cmd_patients_show(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        _print(args, api.get_patient(args.patient))
    return 0


def cmd_patients_delete(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        body = api.delete_patient(args.patient)
    _print(args, body, f"patient {args.patient}: deleted")
    return 0


# -- track -------------------------------------------------------------------------
def _frames(video: Path, width: int, height: int, limit: int | None,
            crop: tuple[int, int, int, int] | None = None) -> Iterator[Any]:
    """The video's frames, after checking the first against the camera's size (with
    a real scope's ``crop``: that it contains the crop; the frames go as recorded)."""
    from breathvl.io.video import read_frames

    it = read_frames(video)
    first = next(it, None)
    if first is None:
        raise UsageError(f"{video} has no frames")
    h, w = first.shape[:2]
    if crop is not None:
        x, y, cw, ch = crop
        if x + cw > w or y + ch > h:
            raise UsageError(f"{video} has {w}x{h} frames, which do not contain the "
                             f"camera's optics crop {list(crop)} (x, y, width, height)")
    elif (w, h) != (width, height):
        raise UsageError(f"{video} has {w}x{h} frames but the camera says {width}x{height}")
    frames = chain([first], it)
    return islice(frames, limit) if limit is not None else frames


def cmd_track(args: argparse.Namespace) -> int:
    from breathvl.io.case import read_scope
    from breathvl.io.video import count_frames
    from breathvl_client.connection import (
        auth_metadata,
        default_gateway,
        grpc_channel,
        resolve_token,
    )
    from breathvl_client.grpc_track import TrackConfig, TrackStream
    from breathvl_client.progress import TrackBar
    from breathvl_client.results import write_track_result

    if args.start_depth is not None and args.start_branch is None:
        raise UsageError("--start-depth needs --start-branch")
    intrinsics, fps, optics = read_scope(args.camera)  # a real scope's optics are sent
    token = resolve_token(args.token)
    tls = _tls(args)
    target = args.gateway or default_gateway()
    cfg = TrackConfig(patient_id=args.patient, camera=intrinsics, fps=fps, method=args.method,
                      map_version=args.map_version, schedule=args.schedule,
                      image_format=args.image_format, fast=args.fast,
                      max_pending_frames=args.max_pending, start_branch=args.start_branch,
                      start_depth=args.start_depth or 0.0, resume=args.resume,
                      resume_timeout_s=args.resume_timeout, record=args.record,
                      optics=optics)
    igtl = None
    if args.igtl is not None:
        from breathvl_client.igtl import IgtlPoses, IgtlSender, parse_igtl_target

        host, port = parse_igtl_target(args.igtl)
        igtl = IgtlPoses(IgtlSender(host, port, warn=lambda m: print(m, file=sys.stderr)))
        igtl.sender.wait_connected(2.0)  # the first poses go out when it is there at once
    frames = _frames(args.video, intrinsics.width, intrinsics.height, args.frames,
                     optics.crop if optics is not None else None)
    total = count_frames(args.video)
    if args.frames is not None:
        total = min(total, args.frames) if total > 0 else args.frames
    bar = TrackBar(total, desc=f"track {args.method}", enabled=not args.no_progress)
    with grpc_channel(target, tls) as channel:
        stream = TrackStream(channel, cfg, frames, auth_metadata(token), progress=bar,
                             target=target, listener=igtl)
        try:
            outcome = stream.run()
        finally:
            bar.close()
            igtl_stats = igtl.sender.close() if igtl is not None else None
    c = outcome.collector
    error = outcome.error
    summary = c.summary(
        outcome.wall_s, outcome.frames_sent, patient_id=args.patient, method=args.method,
        schedule=args.schedule, fast=bool(args.fast), format=args.image_format,
        fps_video=fps, gateway=target,
        stream_error=None if error is None else {"code": error.code, "message": error.details},
        resume={"reconnects": outcome.reconnects, "frames_retracked": outcome.frames_retracked,
                "frames_lost": outcome.frames_lost},
        igtl=None if igtl_stats is None else {"target": args.igtl, **vars(igtl_stats)},
        recording_id=stream.recording_id, first_pose_s=outcome.first_pose_s)
    if c.poses or c.statuses:
        write_track_result(args.out, c, summary)
    if error is not None:
        raise error
    timing = summary["timing_ms"]
    stages = ", ".join(f"{k} {v['p50']:.1f}/{v['p95']:.1f}" for k, v in timing.items()
                       if v["p50"] is not None)
    fps_txt = f"{summary['fps']:.1f}" if summary["fps"] is not None else "-"
    if summary["fps_steady"] is not None:
        fps_txt += f" ({summary['fps_steady']:.1f} after the first)"
    print(f"{args.method} via {target}: {summary['frames']} of {summary['frames_sent']} "
          f"frames tracked at {fps_txt} frames/s; {summary['frames_dropped']} dropped, "
          f"{summary['frames_rejected']} rejected; {summary['proposals']} proposals, "
          f"semantic init on {summary['semantic_valid']}")
    if outcome.first_pose_s is not None:
        print(f"first pose {outcome.first_pose_s:.2f} s after the open request")
    if outcome.reconnects:
        print(f"session resumed after {outcome.reconnects} reconnect(s): "
              f"{outcome.frames_retracked} frames tracked again, {outcome.frames_lost} lost")
    if igtl_stats is not None:
        print(f"OpenIGTLink {args.igtl}: {igtl_stats.sent} poses sent, {igtl_stats.skipped} "
              f"skipped while no server was there, {igtl_stats.disconnects} disconnects")
    states = summary["tracking_states"]
    if states is not None:
        print("frames per tracking state: " + ", ".join(f"{k} {v}" for k, v in states.items()))
    if stages:
        print(f"latency ms p50/p95: {stages}")
    if stream.recording_id:
        print(f"recorded as {stream.recording_id} (recordings fetch {stream.recording_id} "
              "--out DIR)")
    print(f"result -> {args.out}")
    return 0


# -- jobs --------------------------------------------------------------------------
def cmd_jobs_submit(args: argparse.Namespace) -> int:
    patient, video, camera = args.patient, args.video, args.camera
    method, version = args.method, args.map_version
    if args.recording is not None:
        if patient is not None or video is not None or camera is not None:
            raise UsageError("jobs submit takes --recording or --patient/--video/--camera, "
                             "not both")
        from breathvl.io.recording import CAMERA_JSON, VIDEO_MP4
        from breathvl_client.replay import read_recording

        info = read_recording(args.recording)
        video, camera = args.recording / VIDEO_MP4, args.recording / CAMERA_JSON
        if not video.is_file():
            raise UsageError(f"{video}: no such file (fetch the recording again: the "
                             "gateway builds it)")
        patient = info.patient_id
        method = method or info.method
        version = info.map_version if version is None else version
    elif patient is None or video is None or camera is None:
        raise UsageError("jobs submit needs --patient, --video and --camera, or --recording")
    from breathvl.io.optics import read_optics

    fov = read_optics(camera).fov  # a mask field of view goes with its image
    fov_mask = fov.mask_file if fov is not None and fov.kind == "mask" else None
    if fov_mask is not None and not fov_mask.is_file():
        raise UsageError(f"{camera}: optics.fov names the mask image {fov_mask}, which "
                         "does not exist")
    with _rest(args) as api:
        body = api.submit_job(patient, video, camera, args.poses_gt, args.labels, method,
                              version, fov_mask=fov_mask)
    job_id = body.get("job_id") if isinstance(body, dict) else None
    if not job_id:
        from breathvl_client.errors import ServerError

        raise ServerError("the REST API accepted the job but returned no job_id")
    _print(args, body, str(job_id))
    return 0


def _job_line(job: dict[str, Any]) -> str:
    progress = job.get("progress") or {}
    done, total = progress.get("frames_done"), progress.get("frames_total")
    line = f"job {job.get('job_id')}: {job.get('status')}"
    if done is not None:
        line += f", {done}/{total if total else '?'} frames"
    if job.get("error"):
        line += f"; error: {job['error']}"
    if job.get("results"):
        line += f"; results: {', '.join(str(n) for n in job['results'])}"
    return line


def cmd_jobs_status(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        job = api.job(args.job_id)
    _print(args, job, _job_line(job))
    return 0


def cmd_jobs_wait(args: argparse.Namespace) -> int:
    from breathvl_client.progress import JobBar

    bar = JobBar(f"job {args.job_id}", enabled=not args.no_progress)
    try:
        with _rest(args) as api:
            job = api.wait_job(args.job_id, interval_s=args.interval, timeout_s=args.timeout,
                               on_update=bar.update)
    finally:
        bar.close()
    _print(args, job, _job_line(job))
    if job.get("status") == "failed":
        print(f"breathvl-client: error: job {args.job_id} failed: {job.get('error')}",
              file=sys.stderr)
        return 1
    return 0


def cmd_jobs_fetch(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        paths = api.fetch_results(args.job_id, args.out)
    for p in paths:
        print(p)
    return 0


# -- recordings --------------------------------------------------------------------
def cmd_recordings_list(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        print(json.dumps(api.list_recordings(), indent=2))
    return 0


def cmd_recordings_fetch(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        paths = api.fetch_recording(args.recording_id, args.out)
    for p in paths:
        print(p)
    return 0


def cmd_recordings_delete(args: argparse.Namespace) -> int:
    with _rest(args) as api:
        body = api.delete_recording(args.recording_id)
    _print(args, body, f"recording {args.recording_id}: deleted")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from breathvl.io.recording import FRAMES_BIN, read_frames_bin
    from breathvl_client.connection import (
        auth_metadata,
        default_gateway,
        grpc_channel,
        resolve_token,
    )
    from breathvl_client.grpc_track import TrackStream
    from breathvl_client.progress import TrackBar
    from breathvl_client.replay import (
        LIVE_SCHEDULE_NOTE,
        compare_poses,
        poses_expected_to_match,
        read_recording,
        replay_config,
    )
    from breathvl_client.results import write_track_result

    folder: Path = args.recording
    info = read_recording(folder)
    cfg = replay_config(folder, info, args.max_pending)
    out = args.out if args.out is not None else folder / "replay"
    token = resolve_token(args.token)
    tls = _tls(args)
    target = args.gateway or default_gateway()
    bar = TrackBar(info.frames, desc=f"replay {info.method}", enabled=not args.no_progress)
    with grpc_channel(target, tls) as channel:
        stream = TrackStream(channel, cfg, read_frames_bin(folder / FRAMES_BIN),
                             auth_metadata(token), progress=bar, target=target)
        try:
            outcome = stream.run()
        finally:
            bar.close()
    c = outcome.collector
    diff = compare_poses(folder, [f.frame for f in c.frames], c.poses)
    expected = poses_expected_to_match(folder, info.schedule, c.proposals)
    error = outcome.error
    summary = c.summary(
        outcome.wall_s, outcome.frames_sent, patient_id=info.patient_id, method=info.method,
        schedule=info.schedule, fast=True, gateway=target, replay_of=info.recording_id,
        pose_difference={**diff.to_dict(), "expected_to_match": expected},
        stream_error=None if error is None else {"code": error.code, "message": error.details})
    if c.poses or c.statuses:
        write_track_result(out, c, summary)
    if error is not None:
        raise error
    print(f"replay of {info.recording_id} via {target}: {summary['frames']} of "
          f"{summary['frames_sent']} frames tracked")
    if diff.position_mm is None or diff.rotation_deg is None:
        print("no frame to compare with the recording's poses")
    else:
        print(f"largest pose difference to the recording over {diff.frames} frames: "
              f"{diff.position_mm:.3g} mm, {diff.rotation_deg:.3g} deg"
              + (f" ({diff.missing} recorded frames without a pose)" if diff.missing else ""))
    if not expected:
        print(f"note: {LIVE_SCHEDULE_NOTE}")
    print(f"result -> {out}")
    return 0


# -- entry point -------------------------------------------------------------------
STDOUT_CLOSED = 141
"""The exit code when stdout's reader went away (128 + SIGPIPE, as a shell reports)."""


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            return _main(argv)
        except SystemExit as e:  # argparse's --help swallows a failed write
            if e.code in (0, None) and _stdout_has_no_reader():
                raise BrokenPipeError from None
            raise
        finally:
            sys.stdout.flush()  # a closed pipe shows here, not as noise at exit
    except BrokenPipeError:  # Python's recipe: stdout to /dev/null, no traceback
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except (OSError, ValueError):  # no file descriptor (a captured stdout)
            pass
        return STDOUT_CLOSED


def _stdout_has_no_reader() -> bool:
    """Whether stdout is a pipe whose reader has gone (poll says POLLERR; False
    where poll cannot tell)."""
    import select

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):
        return False


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ClientError as e:
        print(f"breathvl-client: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("breathvl-client: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        raise  # stdout's reader went away: main ends quietly
    except OSError as e:  # a folder that cannot be written, a file gone meanwhile
        where = f"{e.filename}: " if e.filename else ""
        print(f"breathvl-client: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except Exception as e:  # library errors with a user message (unreadable camera.json...)
        from breathvl.errors import BreathVLError

        if isinstance(e, BreathVLError):
            lines = (line.strip() for line in str(e).splitlines())
            print(f"breathvl-client: error: {'; '.join(s for s in lines if s)}",
                  file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
