"""How many live sessions the stack holds: N = 1, 2, 3, ... concurrent ``Track``
sessions paced like live video, until the latency or the drops pass their limits.

    python bench/load.py --out out/bench [--fps 15] [--duration 20] [--max-n 8]
                         [--p95-ms 100] [--max-drop-pct 1] [--max-total-s 600]
                         [--keep-going] [--stages remote|local] [--min-n 1]

Starts the stack on free loopback ports (redis-server, perception, registration,
vlm and the gateway as local processes, tests/stack/services.py, with
``BREATHVL_MAX_SESSIONS`` = ``--max-n``; files in OUT/load/stack), uploads a phantom
case's map through the REST API (case seed ``--seed``, ``--frames`` frames at
200x200, cached in OUT/phantoms), runs one unmeasured warm-up session (the services
build the patient's map on their first call; the vlm service's atlas is built before
it, by a ``Prepare`` call), then for N = 1, 2, ...:
N sessions at once, each on its own channel, the defaults of a live client
(``--method breath-vl``, the ``live`` semantic schedule, back-pressure ``drop``,
JPEG frames), each sending one frame every 1/``--fps`` s on its own clock (starts
staggered by 1/(fps N) s, as independent scopes are) for ``--duration`` s, then
closing.

Per N it records: frames sent, poses received, frames dropped (``FrameError
FRAME_DROPPED``) in %, other frame errors, held frames (sent, and answered by
neither a pose nor an error when the stream closed; the target is zero), the
end-to-end latency p50/p95/p99 (frame handed to gRPC -> its ``PoseUpdate``
received, on the client), the gateway's own p50 (frame received -> tracked), the
frames per second the stack tracked in total (poses over the time from the first
frame sent to the last answer), the longest close (last frame sent -> the
stream's end), and the CPU of each process over the level per pose received (ms;
user + system time from Linux's /proc, this bench's own process as ``client``)
with the cores they kept busy. Frames sent in each session's
first ``--warmup`` s are left out of the latency and drop figures (they are sent
and answered all the same). It stops after the first N whose p95 passes
``--p95-ms`` or whose drops pass ``--max-drop-pct`` (unless ``--keep-going``), at
``--max-n``, or when the next N would end past ``--max-total-s``. Writes OUT/load/load.json and load.md,
prints the table and the largest N that met both limits. Nothing is asserted: it
measures this machine (see docs/load.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from case_sets import cached_phantom  # noqa: E402

from breathvl.io.case import read_camera  # noqa: E402
from breathvl.io.video import read_frames  # noqa: E402
from breathvl.metrics.summary import summarize_values  # noqa: E402
from breathvl_client.rest import RestClient  # noqa: E402
from breathvl_wire.v1 import (  # noqa: E402
    common_pb2,
    semantic_pb2,
    semantic_pb2_grpc,
    tracking_pb2,
    tracking_pb2_grpc,
)
from services.common import wire  # noqa: E402
from tests.stack.services import TOKEN, Stack, start_stack  # noqa: E402

PATIENT = "load-phantom"
AUTH = (("authorization", f"Bearer {TOKEN}"),)


@dataclass
class SessionResult:
    """One session's counts; latencies in ms, of the measured frames only."""

    sent: int = 0
    poses: int = 0
    dropped: int = 0
    other_errors: int = 0
    measured_sent: int = 0
    measured_dropped: int = 0
    latency_ms: list[float] = field(default_factory=list)
    gateway_ms: list[float] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    status_error: str = ""
    closed: bool = False
    first_sent: float = float("nan")
    last_sent: float = float("nan")
    last_answer: float = float("nan")
    ended: float = float("nan")


class Session:
    """One paced ``Track`` session in two threads (gRPC's sender, our reader)."""

    def __init__(self, target: str, open_req: tracking_pb2.TrackRequest,
                 images: list[Any], fps: float, duration_s: float, warmup_s: float,
                 start_at: float) -> None:
        self.open_req, self.images = open_req, images
        self.fps, self.duration_s, self.warmup_s = fps, duration_s, warmup_s
        self.start_at = start_at
        self.sent_at: dict[int, float] = {}
        self.result = SessionResult()
        self.channel = grpc.insecure_channel(target)
        self.stub = tracking_pb2_grpc.TrackerStub(self.channel)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _requests(self) -> Iterator[tracking_pb2.TrackRequest]:
        yield self.open_req
        n = int(round(self.duration_s * self.fps))
        t0 = max(self.start_at, time.perf_counter())
        for i in range(n):
            wait = t0 + i / self.fps - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            img = self.images[i % len(self.images)]
            self.sent_at[i] = self.result.last_sent = time.perf_counter()
            if i == 0:
                self.result.first_sent = self.sent_at[i]
            self.result.sent += 1
            if i / self.fps >= self.warmup_s:
                self.result.measured_sent += 1
            yield tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
                image=img, index=i, timestamp=i / self.fps))

    def _measured(self, frame: int) -> bool:
        return frame / self.fps >= self.warmup_s

    def _run(self) -> None:
        r = self.result
        try:
            for resp in self.stub.Track(self._requests(), metadata=AUTH,
                                        timeout=self.duration_s + 120):
                kind = resp.WhichOneof("response")
                now = time.perf_counter()
                if kind in ("pose", "error"):
                    r.last_answer = now
                if kind == "pose":
                    r.poses += 1
                    if self._measured(resp.pose.frame):
                        r.latency_ms.append((now - self.sent_at[resp.pose.frame]) * 1000.0)
                        r.gateway_ms.append(resp.pose.latency_ms.get("gateway", float("nan")))
                        for stage, ms in resp.pose.latency_ms.items():
                            r.stage_ms.setdefault(stage, []).append(ms)
                elif kind == "error":
                    if resp.error.code == "FRAME_DROPPED":
                        r.dropped += 1
                        if self._measured(resp.error.frame):
                            r.measured_dropped += 1
                    else:
                        r.other_errors += 1
                elif kind == "status" and resp.status.state == "closed":
                    r.closed = True
        except grpc.RpcError as e:
            r.status_error = f"{e.code().name}: {e.details()}"
        finally:
            r.ended = time.perf_counter()
            self.channel.close()


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``; nan when
    it is gone or there is no /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stack_pids(stack: Stack) -> dict[str, int]:
    """The pid of each process of the stack, by name (redis-server, the services)."""
    pids = {name: svc.proc.pid for name, svc in stack.services.items() if svc.proc is not None}
    if stack.redis.proc is not None:
        pids["redis-server"] = stack.redis.proc.pid
    return pids


def median(values: list[float]) -> float:
    """The p50 of ``values`` (nan when there are none)."""
    return summarize_values(values, ("p50",), empty=math.nan)["p50"]


def run_level(target: str, open_req: tracking_pb2.TrackRequest, images: list[Any], n: int,
              fps: float, duration_s: float, warmup_s: float,
              pids: dict[str, int] | None = None) -> dict[str, Any]:
    """N concurrent paced sessions; their figures together. With ``pids`` (name ->
    process), also each process's CPU over the level per pose received, ms (this
    bench's own process as ``client``)."""
    pids = pids or {}
    cpu_before = {name: process_cpu_s(pid) for name, pid in pids.items()}
    cpu_before["client"] = sum(os.times()[:2])
    start = time.perf_counter() + 0.5
    sessions = [Session(target, open_req, images, fps, duration_s, warmup_s,
                        start + k / (fps * n)) for k in range(n)]
    for s in sessions:
        s.thread.start()
    for s in sessions:
        s.thread.join(duration_s + 180)
    wall = time.perf_counter() - start
    cpu_s = {name: process_cpu_s(pid) - cpu_before[name] for name, pid in pids.items()}
    cpu_s["client"] = sum(os.times()[:2]) - cpu_before["client"]
    rs = [s.result for s in sessions]
    lat = [x for r in rs for x in r.latency_ms]
    gw = [x for r in rs for x in r.gateway_ms if x == x]
    sent, poses = sum(r.sent for r in rs), sum(r.poses for r in rs)
    dropped, other = sum(r.dropped for r in rs), sum(r.other_errors for r in rs)
    measured_sent = sum(r.measured_sent for r in rs)
    measured_dropped = sum(r.measured_dropped for r in rs)
    return {
        "sessions": n, "frames_sent": sent, "poses": poses, "dropped": dropped,
        "dropped_pct": 100.0 * measured_dropped / measured_sent if measured_sent else float("nan"),
        "other_frame_errors": other, "held": sent - poses - dropped - other,
        "latency_ms": summarize_values(lat, ("p50", "p95", "p99", "max"), empty=math.nan),
        "gateway_ms_p50": median(gw),
        "stage_ms_p50": {st: median([x for r in rs for x in r.stage_ms.get(st, [])])
                         for st in sorted({st for r in rs for st in r.stage_ms})},
        # the stack's rate while frames were in flight: first sent -> last answered
        "stack_fps": poses / (max(r.last_answer for r in rs) - min(r.first_sent for r in rs)),
        "wall_s": wall,
        # last frame sent -> the stream's end (the gateway's close, after the last answer)
        "close_s_max": max(r.ended - r.last_sent for r in rs),
        "closed_cleanly": all(r.closed and not r.status_error for r in rs),
        "stream_errors": [r.status_error for r in rs if r.status_error],
        # CPU per pose received, ms, of each process over the whole level
        "cpu_ms_per_pose": {name: 1000.0 * v / poses if poses else float("nan")
                            for name, v in sorted(cpu_s.items())},
        "cpu_cores": sum(cpu_s.values()) / wall,
    }


def start(workdir: Path, max_n: int, stages: str = "remote") -> Stack:
    """The stack; with ``stages`` ``local`` the gateway perceives and registers itself
    (``BREATHVL_STAGES``) and no perception or registration service runs."""
    services = ("perception", "registration", "vlm") if stages == "remote" else ("vlm",)
    stack = start_stack(workdir, names=services)
    try:
        gateway = stack.service("gateway")
        gateway.env = dict(gateway.env, BREATHVL_MAX_SESSIONS=str(max_n),
                           BREATHVL_LOG_LEVEL="WARNING", BREATHVL_STAGES=stages)
        gateway.start()
    except Exception:
        stack.stop()
        raise
    return stack


def table(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| sessions | frames sent | poses | dropped % | other errors | held "
             "| latency p50 / p95 / p99 ms | gateway p50 ms | stack fps | close s "
             "| CPU ms per pose (cores busy) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lt = r["latency_ms"]
        lines.append(f"| {r['sessions']} | {r['frames_sent']} | {r['poses']} | "
                     f"{r['dropped_pct']:.1f} | {r['other_frame_errors']} | {r['held']} | "
                     f"{lt['p50']:.0f} / {lt['p95']:.0f} / {lt['p99']:.0f} | "
                     f"{r['gateway_ms_p50']:.0f} | {r['stack_fps']:.1f} | "
                     f"{r['close_s_max']:.1f} | {cpu_cell(r)} |")
    return lines


def cpu_cell(row: dict[str, Any]) -> str:
    """``48.1 (1.42): gateway 16.6, registration 15.0, ...``: the CPU per pose of every
    process (the client's included), the cores they kept busy, and each process's
    share, largest first."""
    per = row.get("cpu_ms_per_pose") or {}
    if not per:
        return "-"
    parts = ", ".join(f"{name} {ms:.1f}" for name, ms in
                      sorted(per.items(), key=lambda kv: -kv[1]))
    return f"{sum(per.values()):.1f} ({row['cpu_cores']:.2f}): {parts}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--seed", type=int, default=301)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per N")
    ap.add_argument("--warmup", type=float, default=1.0,
                    help="seconds at the start of each session left out of the figures")
    ap.add_argument("--max-n", type=int, default=8)
    ap.add_argument("--p95-ms", type=float, default=100.0)
    ap.add_argument("--max-drop-pct", type=float, default=1.0)
    ap.add_argument("--max-total-s", type=float, default=600.0)
    ap.add_argument("--method", default="breath-vl")
    ap.add_argument("--max-pending", type=int, default=0,
                    help="the sessions' options.max_pending_frames (0 = the gateway's "
                         "default, BREATHVL_MAX_PENDING_FRAMES)")
    ap.add_argument("--format", default="jpeg", choices=("jpeg", "png", "raw"))
    ap.add_argument("--stages", default="remote", choices=("remote", "local"),
                    help="the gateway's BREATHVL_STAGES: perception and registration in "
                         "their services (remote, default) or inside the gateway (local)")
    ap.add_argument("--min-n", type=int, default=1, help="the first N measured")
    ap.add_argument("--keep-going", action="store_true",
                    help="go on past the first N that fails the limits (up to --max-n): "
                         "the stack's total frame rate as it saturates")
    args = ap.parse_args()
    t_begin = time.perf_counter()
    out = args.out / "load"
    out.mkdir(parents=True, exist_ok=True)
    case = cached_phantom(args.out / "phantoms", args.seed, args.frames)
    k, _ = read_camera(case / "camera.json")
    images = [wire.encode_image(np.asarray(f), args.format) for f in read_frames(case / "video.mp4")]
    open_req = tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
        patient_id=PATIENT, camera=wire.intrinsics_to_proto(k), fps=args.fps,
        method=args.method,
        options=tracking_pb2.SessionOptions(max_pending_frames=args.max_pending)))
    rows: list[dict[str, Any]] = []
    stack = start(out / "stack", args.max_n, args.stages)
    try:
        with RestClient(stack.rest, TOKEN) as api:
            api.upload_map(PATIENT, mesh=case / "airway.ply",
                           centerline=case / "centerline.json")
        # the atlas is built before anything is measured (no worker runs the map's
        # cache job here; the vlm service renders it on this call)
        with grpc.insecure_channel(f"127.0.0.1:{stack.ports['vlm']}") as ch:
            built = semantic_pb2_grpc.SemanticStub(ch).Prepare(semantic_pb2.PrepareRequest(
                map=common_pb2.MapRef(patient_id=PATIENT), camera=wire.intrinsics_to_proto(k),
                self_context=False), timeout=300)
        print(f"semantic atlas built in {built.build_ms / 1000:.1f} s", flush=True)
        warm = run_level(stack.gateway, open_req, images, 1, args.fps, 3.0, 3.0)
        print(f"warm-up session: {warm['poses']} poses", flush=True)
        for n in range(args.min_n, args.max_n + 1):
            if time.perf_counter() - t_begin + args.duration + 30 > args.max_total_s:
                print(f"stopping before N={n}: --max-total-s {args.max_total_s:g} s", flush=True)
                break
            row = run_level(stack.gateway, open_req, images, n, args.fps, args.duration,
                            args.warmup, stack_pids(stack))
            row["met_limits"] = (row["latency_ms"]["p95"] <= args.p95_ms
                                 and row["dropped_pct"] <= args.max_drop_pct
                                 and row["closed_cleanly"])
            rows.append(row)
            print("\n".join(table([row])[2:]), flush=True)
            if not row["met_limits"] and not args.keep_going:
                break
    finally:
        stack.stop()
    best = 0  # the largest N such that 1..N all met the limits
    for r in rows:
        if not r["met_limits"]:
            break
        best = r["sessions"]
    summary = {
        "settings": {name: (str(v) if isinstance(v, Path) else v)
                     for name, v in vars(args).items()},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "loadavg_at_end": os.getloadavg()},
        "largest_n_within_limits": best, "levels": rows,
        "total_s": time.perf_counter() - t_begin,
    }
    (out / "load.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = table(rows)
    lines.append("")
    lines.append(f"Largest N within p95 <= {args.p95_ms:g} ms and drops <= "
                 f"{args.max_drop_pct:g} %: {best} ({args.fps:g} fps each, "
                 f"{args.duration:g} s per N, {os.cpu_count()} CPUs).")
    (out / "load.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
