"""What each process's death costs: the stack under load, one SIGKILL at a time.

    python bench/faults.py --out out/bench [--sessions 3] [--fps 15] [--settle 3]

Starts the stack as local processes on free loopback ports (redis-server with AOF,
perception, registration, vlm, gateway, worker; tests/stack), stores one phantom
case's map (seed 11, 45 frames, cached in OUT/faults/case), streams ``--sessions``
live ``Track`` sessions at ``--fps`` (JPEG, back-pressure ``drop``, the case's frames
looped) in threads, submits a QA job, and then SIGKILLs and restarts, in turn,
perception, registration, vlm, gateway, worker and redis-server. A gateway kill
ends the streams: new sessions are opened once it is back. Before the worker kill a
new job is submitted and the worker is killed while it runs.

For each kill it writes one row of OUT/faults/faults.json and faults.md:

- ``held``, ``dropped``: poses answered ``held:*`` and frames answered
  ``FRAME_DROPPED``, in all sessions, from the kill to the end of the phase;
- ``errors``: other frame errors and streams that ended with a status;
- ``tracked_again_s``: from the kill until every session has a pose with status
  ``ok`` for a frame sent after the kill;
- ``ready_again_s``: until ``/readyz`` answers 200 again (``jobs_again_s``: until
  its ``jobs`` field is ``ok``, for the worker);
- ``recovery_s``: the larger of the two; ``notes``: what happened to the jobs and
  the maps.

Nothing is asserted here (tests/integration/test_faults.py asserts the invariants
over the same scenario): it measures this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import grpc  # noqa: E402
import httpx  # noqa: E402
import numpy as np  # noqa: E402
import redis  # noqa: E402

from breathvl.airway.io import load_map  # noqa: E402
from breathvl.io.case import read_camera  # noqa: E402
from breathvl.io.video import read_frames  # noqa: E402
from breathvl.tracking.status import FrameStatus  # noqa: E402
from breathvl_wire.v1 import tracking_pb2, tracking_pb2_grpc  # noqa: E402
from services.common import wire  # noqa: E402
from services.common.maps import MapStore  # noqa: E402
from tests.stack.processes import RedisServer, free_port  # noqa: E402
from tests.stack.services import TOKEN, Stack  # noqa: E402

PATIENT = "fault-11"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
ORDER = ("perception", "registration", "vlm", "gateway", "worker", "redis-server")


# ---- the stack ---------------------------------------------------------------------
class FaultStack(Stack):
    """tests/stack's Stack with the gateway's production stage deadline (5 s)."""

    def env(self) -> dict[str, str]:
        return dict(super().env(), BREATHVL_STAGE_TIMEOUT_S="5")


def start_fault_stack(workdir: Path) -> FaultStack:
    aof = RedisServer(workdir / "redis", aof=True).start()
    ports = {n: free_port() for n in ("perception", "registration", "vlm", "grpc", "rest")}
    stack = FaultStack(workdir, aof, ports)
    try:
        stack.start("perception", "registration", "vlm", "gateway", "worker")
    except BaseException:
        stack.stop()
        raise
    return stack


def kill_worker(stack: Stack) -> None:
    """SIGKILL the worker and its work horse together (an OOM kill, a lost node)."""
    proc = stack.service("worker").proc
    horses: list[int] = []
    if proc is not None:
        path = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        horses = [int(p) for p in path.read_text().split()] if path.exists() else []
    stack.service("worker").kill()
    for pid in horses:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def kill_and_restart(stack: Stack, name: str) -> None:
    if name == "redis-server":
        assert isinstance(stack.redis, RedisServer) and stack.redis.aof
        stack.redis.kill()
        stack.redis.start()
    elif name == "worker":
        kill_worker(stack)
        stack.service("worker").start()
    else:
        stack.service(name).kill()
        stack.service(name).start()


# ---- sessions ----------------------------------------------------------------------
@dataclass
class Event:
    t: float
    kind: str  # pose, error, status, end
    frame: int = -1
    what: str = ""  # pose status, error code, status state, the end's status code


@dataclass
class Session:
    """One live ``Track`` session streaming the case's frames, looped, at ``fps``."""

    gateway: str
    opening: tracking_pb2.TrackRequest
    frames: list[Any]  # encoded wire images
    fps: float
    name: str
    events: list[Event] = field(default_factory=list)
    sent: dict[int, float] = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self) -> Session:
        self.thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self.thread.start()
        return self

    def _requests(self) -> Iterator[tracking_pb2.TrackRequest]:
        yield self.opening
        gap = 1.0 / self.fps
        next_t = time.monotonic()
        i = 0
        while not self.stop.is_set():
            image = self.frames[i % len(self.frames)]
            with self.lock:
                self.sent[i] = time.monotonic()
            yield tracking_pb2.TrackRequest(frame=tracking_pb2.Frame(
                image=image, index=i, timestamp=i / self.fps))
            i += 1
            next_t += gap
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _add(self, e: Event) -> None:
        with self.lock:
            self.events.append(e)

    def _run(self) -> None:
        try:
            with grpc.insecure_channel(self.gateway) as ch:
                for r in tracking_pb2_grpc.TrackerStub(ch).Track(
                        self._requests(), metadata=AUTH, timeout=3600):
                    now = time.monotonic()
                    kind = r.WhichOneof("response")
                    if kind == "pose":
                        self._add(Event(now, "pose", r.pose.frame, r.pose.status))
                    elif kind == "error":
                        self._add(Event(now, "error", r.error.frame, r.error.code))
                    elif kind == "status":
                        self._add(Event(now, "status", -1, r.status.state))
            self._add(Event(time.monotonic(), "end", -1, "OK"))
        except grpc.RpcError as e:
            self._add(Event(time.monotonic(), "end", -1, e.code().name))

    def close(self) -> None:
        self.stop.set()

    @property
    def ended(self) -> Event | None:
        with self.lock:
            return next((e for e in self.events if e.kind == "end"), None)

    def snapshot(self) -> tuple[list[Event], dict[int, float]]:
        with self.lock:
            return list(self.events), dict(self.sent)

    def ok_after(self, t: float) -> float | None:
        """When the first pose with status ok arrived for a frame sent after ``t``."""
        events, sent = self.snapshot()
        for e in events:
            if e.kind == "pose" and e.what == "ok" and sent.get(e.frame, -1.0) > t:
                return e.t
        return None


class Load:
    """``n`` sessions on the case; reopened after a gateway restart."""

    def __init__(self, stack: Stack, case: Path, n: int, fps: float) -> None:
        k, case_fps = read_camera(case / "camera.json")
        self.opening = tracking_pb2.TrackRequest(open=tracking_pb2.OpenSession(
            patient_id=PATIENT, camera=wire.intrinsics_to_proto(k), fps=case_fps,
            method="breath-vl"))
        self.frames = [wire.encode_image(np.asarray(f), "jpeg")
                       for f in read_frames(case / "video.mp4")]
        self.stack, self.n, self.fps = stack, n, fps
        self.sessions: list[Session] = []
        self.live: list[Session] = []
        self.generation = 0

    def open(self) -> list[Session]:
        self.generation += 1
        self.live = [Session(self.stack.gateway, self.opening, self.frames, self.fps,
                             f"s{self.generation}.{i}").start() for i in range(self.n)]
        self.sessions += self.live
        return self.live

    def close(self) -> None:
        for s in self.sessions:
            s.close()
        for s in self.sessions:
            if s.thread is not None:
                s.thread.join(30)


# ---- jobs and REST -----------------------------------------------------------------
def rest(stack: Stack, method: str, path: str, **kw: Any) -> httpx.Response:
    return httpx.request(method, f"{stack.rest}{path}",
                         headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30, **kw)


def submit_job(stack: Stack, case: Path) -> str:
    files = {n: (n, (case / n).read_bytes()) for n in ("camera.json",)}
    r = rest(stack, "POST", "/v1/jobs", data={"patient_id": PATIENT}, files={
        "video": ("video.mp4", (case / "video.mp4").read_bytes()),
        "camera": files["camera.json"],
        "poses_gt": ("poses_gt.tum", (case / "poses_gt.tum").read_bytes()),
        "labels": ("labels.jsonl", (case / "labels.jsonl").read_bytes())})
    r.raise_for_status()
    return str(r.json()["job_id"])


def job(stack: Stack, job_id: str) -> dict[str, Any]:
    try:
        r = rest(stack, "GET", f"/v1/jobs/{job_id}")
    except httpx.HTTPError as e:
        return {"status": "?", "error": str(e)}
    return dict(r.json()) if r.status_code == 200 else {"status": f"HTTP {r.status_code}"}


def wait_job(stack: Stack, job_id: str, until: tuple[str, ...], timeout: float
             ) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    doc = job(stack, job_id)
    while doc.get("status") not in until and time.monotonic() < deadline:
        time.sleep(0.2)
        doc = job(stack, job_id)
    return doc


def wait_running(stack: Stack, job_id: str, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    doc = job(stack, job_id)
    while not (doc.get("status") == "started" and doc["progress"]["frames_done"] >= 1):
        if time.monotonic() > deadline or doc.get("status") in ("finished", "failed"):
            break
        time.sleep(0.1)
        doc = job(stack, job_id)
    return doc


def readyz(stack: Stack) -> tuple[int, dict[str, Any]]:
    try:
        r = httpx.get(f"{stack.rest}/readyz", timeout=3)
        return r.status_code, dict(r.json())
    except (httpx.HTTPError, ValueError):
        return 0, {}


# ---- the scenario ------------------------------------------------------------------
@dataclass
class Row:
    process: str
    """the process killed (``none``: the baseline, no kill)"""
    sent: int
    """frames the sessions sent in the phase"""
    held: int
    dropped: int
    errors: int
    tracked_again_s: float | None
    ready_again_s: float | None
    jobs_again_s: float | None
    recovery_s: float | None
    notes: str = ""
    statuses: list[str] = field(default_factory=list)
    """every distinct pose status seen in the phase (ok, held:...)"""
    ends: list[str] = field(default_factory=list)
    """how streams ended in the phase (gRPC code names)"""


@dataclass
class Outcome:
    rows: list[Row]
    jobs: dict[str, dict[str, Any]]
    """the jobs' last documents by role: first (submitted at the start), interrupted
    (running when the worker was killed)"""
    maps_after_redis: int
    """versions of the patient's map listed after the redis-server restart"""
    bad_statuses: list[str]
    """pose statuses that are no FrameStatus and frame errors other than FRAME_DROPPED"""


def _sent(load: Load, t_kill: float, t_end: float) -> int:
    return sum(sum(t_kill <= t < t_end for t in s.snapshot()[1].values())
               for s in load.sessions)


def _phase(load: Load, t_kill: float, t_end: float) -> tuple[int, int, int, set[str], list[str]]:
    held = dropped = errors = 0
    statuses: set[str] = set()
    ends: list[str] = []
    for s in load.sessions:
        events, _ = s.snapshot()
        for e in events:
            if not t_kill <= e.t < t_end:
                continue
            if e.kind == "pose":
                statuses.add(e.what)
                held += e.what.startswith("held")
            elif e.kind == "error":
                if e.what == "FRAME_DROPPED":
                    dropped += 1
                else:
                    errors += 1
            elif e.kind == "end":
                ends.append(e.what)
                errors += e.what != "OK"
    return held, dropped, errors, statuses, ends


def run_scenario(workdir: Path, case: Path, sessions: int = 3, fps: float = 15.0,
                 settle_s: float = 3.0, recover_timeout_s: float = 60.0,
                 say: Any = print) -> Outcome:
    """The whole scenario (see the module); stops everything it started."""
    stack = start_fault_stack(workdir)
    load: Load | None = None
    try:
        amap = load_map(case / "airway.ply", case / "centerline.json")
        MapStore(redis.Redis.from_url(stack.redis.url)).put(PATIENT, amap, "mesh+centerline")
        load = Load(stack, case, sessions, fps)
        load.open()
        jobs = {"first": submit_job(stack, case)}
        time.sleep(settle_s)
        t_base = time.monotonic()
        time.sleep(max(settle_s, 5.0))
        t_end = time.monotonic()
        held, dropped, errors, statuses, ends = _phase(load, t_base, t_end)
        rows: list[Row] = [Row("none", _sent(load, t_base, t_end), held, dropped, errors,
                               None, None, None, None, "baseline: no kill",
                               sorted(statuses), ends)]
        for name in ORDER:
            if name == "worker":
                jobs["interrupted"] = submit_job(stack, case)
                wait_running(stack, jobs["interrupted"], recover_timeout_s)
            notes = ""
            if name == "redis-server":  # the jobs end before their store restarts
                for job_id in jobs.values():
                    wait_job(stack, job_id, ("finished", "failed"), 2 * recover_timeout_s)
            t_kill = time.monotonic()
            say(f"kill {name}")
            kill_and_restart(stack, name)
            if name == "gateway":
                for s in load.live:
                    s.close()
                load.open()
            tracked = ready = jobs_ok = None
            deadline = time.monotonic() + recover_timeout_s
            while time.monotonic() < deadline and (tracked is None or ready is None
                                                   or jobs_ok is None):
                now = time.monotonic()
                if tracked is None:
                    times = [s.ok_after(t_kill) for s in load.live]
                    if all(t is not None for t in times):
                        tracked = max(t for t in times if t is not None) - t_kill
                code, doc = readyz(stack)
                if ready is None and code == 200:
                    ready = now - t_kill
                if jobs_ok is None and doc.get("jobs") == "ok":
                    jobs_ok = now - t_kill
                time.sleep(0.1)
            if name == "worker":
                doc = wait_job(stack, jobs["interrupted"], ("finished", "failed"),
                               3 * recover_timeout_s)
                notes = ("interrupted job finished after its retry"
                         if doc.get("status") == "finished" else
                         f"interrupted job {doc.get('status')}: {doc.get('error')}")
            maps = 0
            if name == "redis-server":
                r = rest(stack, "GET", f"/v1/patients/{PATIENT}")
                maps = len(r.json().get("versions", [])) if r.status_code == 200 else 0
                states = {role: job(stack, j).get("status") for role, j in jobs.items()}
                notes = f"map versions after restart: {maps}; jobs: {states}"
            time.sleep(settle_s)
            t_end = time.monotonic()
            held, dropped, errors, statuses, ends = _phase(load, t_kill, t_end)
            candidates = [x for x in (tracked, ready) if x is not None]
            recovery = max(candidates) if len(candidates) == 2 else None
            rows.append(Row(name, _sent(load, t_kill, t_end), held, dropped, errors, _r(tracked), _r(ready), _r(jobs_ok),
                            _r(recovery), notes, sorted(statuses), ends))
            say(f"  {rows[-1]}")
        bad: list[str] = []
        for s in load.sessions:
            for e in s.snapshot()[0]:
                if e.kind == "pose" and not _known_status(e.what):
                    bad.append(f"{s.name} frame {e.frame}: {e.what}")
                if e.kind == "error" and e.what != "FRAME_DROPPED":
                    bad.append(f"{s.name} frame {e.frame}: {e.what}")
        job_docs = {role: job(stack, j) for role, j in jobs.items()}
        r = rest(stack, "GET", f"/v1/patients/{PATIENT}")
        maps = len(r.json().get("versions", [])) if r.status_code == 200 else 0
        return Outcome(rows, job_docs, maps, bad)
    finally:
        if load is not None:
            load.close()
        stack.stop()


def _known_status(text: str) -> bool:
    try:
        FrameStatus.parse(text)
    except ValueError:
        return False
    return True


def _r(x: float | None) -> float | None:
    return None if x is None else round(x, 2)


def table(rows: list[Row]) -> str:
    def s(x: float | None) -> str:
        return "-" if x is None else f"{x:.1f}"

    lines = ["| process killed | frames sent | frames held | frames dropped | errors "
             "| tracked again, s | ready again, s | recovery, s | notes |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        notes = r.notes
        if r.process == "worker":
            notes = f"jobs ok again after {s(r.jobs_again_s)} s; {notes}"
        if r.ends:
            notes = f"streams ended: {', '.join(sorted(set(r.ends)))}; {notes}".rstrip("; ")
        lines.append(f"| {r.process} | {r.sent} | {r.held} | {r.dropped} | {r.errors} | "
                     f"{s(r.tracked_again_s)} | {s(r.ready_again_s)} | {s(r.recovery_s)} | "
                     f"{notes} |")
    return "\n".join(lines)


def phantom_case(root: Path) -> Path:
    case = root / "case"
    if not (case / "video.mp4").is_file():
        from breathvl.sim.case import CaseSettings, generate_case

        generate_case(case, CaseSettings(seed=11, frames=45, degradations="none"))
    return case


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/bench"))
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--settle", type=float, default=3.0, help="s between phases")
    args = ap.parse_args()
    out = args.out / "faults"
    out.mkdir(parents=True, exist_ok=True)
    case = phantom_case(out)
    t0 = time.monotonic()
    outcome = run_scenario(out / "stack", case, args.sessions, args.fps, args.settle)
    doc = {"sessions": args.sessions, "fps": args.fps, "host": socket.gethostname(),
           "cpus": os.cpu_count(), "wall_s": round(time.monotonic() - t0, 1),
           "rows": [asdict(r) for r in outcome.rows],
           "jobs": {k: {"status": v.get("status"), "error": v.get("error")}
                    for k, v in outcome.jobs.items()},
           "maps_after_redis": outcome.maps_after_redis, "bad": outcome.bad_statuses}
    (out / "faults.json").write_text(json.dumps(doc, indent=2))
    md = (f"{args.sessions} live sessions at {args.fps:g} fps and a QA job; each process "
          f"SIGKILLed and restarted in turn ({os.cpu_count()} CPUs, "
          f"{doc['wall_s']} s in all).\n\n{table(outcome.rows)}\n\n"
          f"Jobs: {doc['jobs']}. Frames with a bad status: {len(outcome.bad_statuses)}.\n")
    (out / "faults.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
