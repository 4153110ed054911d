#!/usr/bin/env python3
"""The BREATH-VL stack as local processes, without Docker (``make up|down|status``).

::

    python scripts/stack.py up     [--out OUT] [--timeout S]
    python scripts/stack.py down   [--out OUT]
    python scripts/stack.py status [--out OUT] [--json]
    python scripts/stack.py token  [--out OUT]   (the token; its copy and a Redis password for compose)

``up`` starts redis-server (127.0.0.1, port ``$BREATHVL_STACK_REDIS_PORT``, default
6380 so that a system Redis on 6379 is left alone; AOF persistence, data in
``OUT/stack/redis``) and the five processes ``python -m services.<name>``
(perception, registration, vlm, gateway, worker) from the repository root, each in
its own session (process group), logging to ``OUT/stack/logs/<name>.log``, its pid
in ``OUT/stack/pids/<name>.pid``. The API token is generated once into
``OUT/stack/api-token`` (mode 600) and handed over as ``BREATHVL_API_TOKEN_FILE``.
It then waits until the gateway's ``/readyz`` answers 200 and the worker is
registered in Redis, and prints what runs where. When a process exits or the wait
times out (``--timeout``, default ``$BREATHVL_STACK_TIMEOUT`` or 120 s), it says
which process failed, shows the end of its log, and stops everything it started.
``up`` on a running stack says so and does nothing.

``status`` lists each process and the gateway's ``/readyz``. Its exit code: 0 when
the whole stack runs and ``/readyz`` is 200; 3 (``NOT_RUNNING``, as ``systemctl status``
of a stopped unit) when nothing of it runs, which ``make status`` reports as a plain
answer and exits 0 on; 1 when it is partly up or not ready (``make status`` then
fails).

``down`` stops exactly what ``up`` started: for each pid file, it checks that the
process is still that one (``/proc/<pid>/stat`` start time and ``cmdline``) before
sending SIGTERM to its process group, then SIGKILL after ``--grace`` s (default
15), and removes the pid files. A pid file whose process is gone (or whose pid now
belongs to another program) is removed without signalling anything.

**The served VLM** (``BREATHVL_STACK_VLM=served``; default ``atlas``, the embedded
backend): ``up`` first starts one more process, ``vlm-engine``: ``python -m
breathvl.cli vlm serve`` (``transformers serve`` on CPU; the ``vlm`` extra, which
``make setup`` installs) on ``127.0.0.1:$BREATHVL_STACK_VLM_ENGINE_PORT`` (default
8000) with the shipped model, or the model folder ``$BREATHVL_STACK_VLM_MODEL_DIR``;
it waits for the engine's line ``serving MODEL_ID at URL`` in its log, and starts
the vlm service with the ``openai`` backend pointed at it
(``BREATHVL_SEMANTIC_BACKEND=openai``, ``BREATHVL_VLM_BASE_URL=URL``,
``BREATHVL_VLM_MODEL=MODEL_ID``). ``BREATHVL_STACK_VLM=served+atlas`` does the same
with the ``atlas+openai`` backend: the engine's answers fused with the atlas's
posterior. ``down`` stops it with the rest; ``status`` lists it.
``BREATHVL_STACK_VLM_THREADS`` sets the engine's CPU threads.

Ports (the services' own variables, defaults as theirs): ``BREATHVL_GRPC_PORT``
50051 and ``BREATHVL_REST_PORT`` 8080 (gateway), ``BREATHVL_PERCEPTION_PORT``
50052, ``BREATHVL_REGISTRATION_PORT`` 50053, ``BREATHVL_VLM_PORT`` 50054;
``BREATHVL_BIND`` (default 127.0.0.1). Metrics ports are off unless
``BREATHVL_STACK_METRICS_PORT`` is set: then perception, registration and vlm get
that port and the next two. Every other ``BREATHVL_*`` variable is passed through.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stack_processes import ENGINE, PidFile, stop_processes  # noqa: E402  (the processes)

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # services.common.healthcheck, for the readiness checks
    sys.path.insert(0, str(REPO))
SERVICES = ("perception", "registration", "vlm", "gateway", "worker")
ALL = ("redis", *SERVICES)
KNOWN = (*ALL, ENGINE)
"""Every process a stack may have (pid files)."""
VLM_MODES = ("atlas", "served", "served+atlas")
_SERVING = re.compile(r"^serving (\S+) at (http://\S+/v1)$", re.MULTILINE)
NOT_RUNNING = 3
"""``status``'s exit code when nothing of the stack runs (see the module docstring)."""
PORT_DEFAULTS = {"BREATHVL_GRPC_PORT": 50051, "BREATHVL_REST_PORT": 8080,
                 "BREATHVL_PERCEPTION_PORT": 50052, "BREATHVL_REGISTRATION_PORT": 50053,
                 "BREATHVL_VLM_PORT": 50054, "BREATHVL_STACK_REDIS_PORT": 6380}
LOG_TAIL_LINES = 25


class StackError(Exception):
    """An expected failure, printed as ``stack: <message>`` with exit code 1."""


# -- configuration -------------------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """Where a stack's files live and which ports it uses."""

    out: Path
    ports: dict[str, int]
    bind: str
    env_in: Mapping[str, str]

    @staticmethod
    def from_env(out: Path, env: Mapping[str, str] = os.environ) -> Layout:
        ports = {}
        for var, default in PORT_DEFAULTS.items():
            raw = env.get(var, "") or str(default)
            try:
                ports[var] = int(raw)
            except ValueError:
                raise StackError(f"{var}={raw!r} is not a port number") from None
        vlm = env.get("BREATHVL_STACK_VLM", "") or "atlas"
        if vlm not in VLM_MODES:
            raise StackError(f"BREATHVL_STACK_VLM={vlm!r}: choose atlas (the embedded "
                             "backend, the default), served (the shipped VLM behind "
                             "`breathvl vlm serve`) or served+atlas (both, fused)")
        raw = env.get("BREATHVL_STACK_VLM_ENGINE_PORT", "") or "8000"
        try:
            ports["BREATHVL_STACK_VLM_ENGINE_PORT"] = int(raw)
        except ValueError:
            raise StackError(f"BREATHVL_STACK_VLM_ENGINE_PORT={raw!r} is not a port "
                             "number") from None
        return Layout(out, ports, env.get("BREATHVL_BIND") or "127.0.0.1", env)

    @property
    def served_vlm(self) -> bool:
        """Whether ``up`` starts the VLM engine (``BREATHVL_STACK_VLM=served`` or
        ``served+atlas``)."""
        return self.vlm_mode != "atlas"

    @property
    def vlm_mode(self) -> str:
        """``BREATHVL_STACK_VLM``: one of :data:`VLM_MODES` (checked by ``from_env``)."""
        return self.env_in.get("BREATHVL_STACK_VLM", "") or "atlas"

    @property
    def semantic_backend(self) -> str:
        """The vlm service's backend: ``atlas``, ``openai`` (served) or ``atlas+openai``
        (served+atlas)."""
        return {"atlas": "atlas", "served": "openai"}.get(self.vlm_mode, "atlas+openai")

    def expected(self) -> tuple[str, ...]:
        """The processes ``up`` starts, in order."""
        return ("redis", ENGINE, *SERVICES) if self.served_vlm else ALL

    @property
    def run(self) -> Path:
        return self.out / "stack"

    @property
    def logs(self) -> Path:
        return self.run / "logs"

    @property
    def pids(self) -> Path:
        return self.run / "pids"

    @property
    def token_file(self) -> Path:
        return self.run / "api-token"

    @property
    def host(self) -> str:
        """Where to connect to what listens on ``bind``."""
        return "127.0.0.1" if self.bind in ("0.0.0.0", "::", "") else self.bind

    def port(self, var: str) -> int:
        return self.ports[var]

    @property
    def redis_url(self) -> str:
        return f"redis://127.0.0.1:{self.port('BREATHVL_STACK_REDIS_PORT')}/0"

    @property
    def tls(self) -> bool:
        return bool(self.env_in.get("BREATHVL_TLS_CERT"))

    @property
    def rest_url(self) -> str:
        scheme = "https" if self.tls else "http"
        return f"{scheme}://{self.host}:{self.port('BREATHVL_REST_PORT')}"

    def grpc_target(self, name: str) -> str:
        var = {"perception": "BREATHVL_PERCEPTION_PORT",
               "registration": "BREATHVL_REGISTRATION_PORT", "vlm": "BREATHVL_VLM_PORT",
               "gateway": "BREATHVL_GRPC_PORT"}[name]
        return f"{self.host}:{self.port(var)}"

    def engine_argv(self, python: str) -> list[str]:
        """``breathvl vlm serve`` as the ``vlm-engine`` process runs it."""
        argv = [python, "-m", "breathvl.cli", "vlm", "serve", "--host", "127.0.0.1",
                "--port", str(self.port("BREATHVL_STACK_VLM_ENGINE_PORT"))]
        if self.env_in.get("BREATHVL_STACK_VLM_MODEL_DIR"):
            argv += ["--model", self.env_in["BREATHVL_STACK_VLM_MODEL_DIR"]]
        if self.env_in.get("BREATHVL_STACK_VLM_THREADS"):
            argv += ["--threads", self.env_in["BREATHVL_STACK_VLM_THREADS"]]
        return argv

    def where(self, name: str) -> str:
        if name == "redis":
            return self.redis_url
        if name == ENGINE:
            served = engine_serving(self)
            return (f"{served[1]} (model {served[0]})" if served is not None else
                    f"http://127.0.0.1:{self.port('BREATHVL_STACK_VLM_ENGINE_PORT')}/v1")
        if name == "gateway":
            return f"gRPC {self.grpc_target('gateway')}, REST {self.rest_url} (/docs)"
        if name == "worker":
            return "RQ worker on redis"
        return f"gRPC {self.grpc_target(name)}"

    def service_env(self) -> dict[str, str]:
        """The environment of the service processes."""
        env = {k: v for k, v in self.env_in.items() if k != "BREATHVL_API_TOKEN"}
        env.update({
            "BREATHVL_REDIS_URL": self.redis_url, "BREATHVL_BIND": self.bind,
            "BREATHVL_API_TOKEN_FILE": str(self.token_file.resolve()),
            "BREATHVL_DATA_DIR": self.env_in.get("BREATHVL_DATA_DIR")
            or str((self.run / "data").resolve()),
            "BREATHVL_PERCEPTION_TARGET": self.grpc_target("perception"),
            "BREATHVL_REGISTRATION_TARGET": self.grpc_target("registration"),
            "BREATHVL_VLM_TARGET": self.grpc_target("vlm"),
            "PYTHONUNBUFFERED": "1",
        })
        # OpenBLAS threads sleep at once after a call instead of spinning for ~0.1 s:
        # the spinning vlm took the cores registration needed (docs/configuration.md)
        env.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
        for var in PORT_DEFAULTS:
            if var != "BREATHVL_STACK_REDIS_PORT":
                env[var] = str(self.port(var))
        return env

    def metrics_port(self, name: str) -> str:
        base = self.env_in.get("BREATHVL_STACK_METRICS_PORT")
        offset = {"perception": 0, "registration": 1, "vlm": 2}.get(name)
        if not base or offset is None:
            return "0"
        return str(int(base) + offset)

    def listening_ports(self) -> dict[str, int]:
        """What must be free before ``up``: name -> port."""
        engine = ({"vlm engine": self.port("BREATHVL_STACK_VLM_ENGINE_PORT")}
                  if self.served_vlm else {})
        return {**engine, "redis": self.port("BREATHVL_STACK_REDIS_PORT"),
                "perception": self.port("BREATHVL_PERCEPTION_PORT"),
                "registration": self.port("BREATHVL_REGISTRATION_PORT"),
                "vlm": self.port("BREATHVL_VLM_PORT"),
                "gateway gRPC": self.port("BREATHVL_GRPC_PORT"),
                "gateway REST": self.port("BREATHVL_REST_PORT")}


def write_compose_secret(token_file: Path, secret: Path) -> Path:
    """Copy the token to the compose secret ``secret`` (its folder mode 700, the
    file mode 644: compose bind-mounts it as it is, and the containers' user, uid
    10001, must read it; on the host the folder keeps others out)."""
    secret.parent.mkdir(parents=True, exist_ok=True)
    os.chmod(secret.parent, 0o700)
    tmp = secret.with_name(secret.name + ".tmp")
    tmp.write_text(token_file.read_text())
    os.chmod(tmp, 0o644)
    os.replace(tmp, secret)
    return secret


def ensure_compose_password(secret: Path) -> Path:
    """Create the compose secret ``secret`` (Redis' password) when absent, mode 644 in
    a mode-700 folder as :func:`write_compose_secret`; kept once made (the running
    containers use it)."""
    secret.parent.mkdir(parents=True, exist_ok=True)
    os.chmod(secret.parent, 0o700)
    if not secret.is_file() or not secret.read_text().strip():
        tmp = secret.with_name(secret.name + ".tmp")
        tmp.write_text(secrets.token_urlsafe(32) + "\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, secret)
    return secret


def ensure_token(path: Path) -> Path:
    """Create the API token file (mode 600) when absent; returns its path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        if not path.read_text().strip():
            raise StackError(f"the API token file {path} is empty; delete it to get a new "
                             "one") from None
        return path
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_urlsafe(32) + "\n")
    return path


# -- processes (scripts/stack_processes.py) -------------------------------------------
def engine_serving(layout: Layout) -> tuple[str, str] | None:
    """(model id, base URL) from the ``serving MODEL_ID at URL`` line that the
    engine wrote into its log since the last ``up``; None before it is ready."""
    try:
        text = (layout.logs / f"{ENGINE}.log").read_text(errors="replace")
    except OSError:
        return None
    found = _SERVING.findall(text.rsplit("--- stack up ", 1)[-1])
    return (str(found[-1][0]), str(found[-1][1])) if found else None


def pid_files(layout: Layout) -> dict[str, PidFile | None]:
    """Every name -> its pid file (None when absent or unreadable)."""
    return {n: PidFile.read(n, layout.pids / f"{n}.pid") for n in KNOWN}


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no log)"
    return "\n".join(text.splitlines()[-lines:]) or "(empty log)"


def port_in_use(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.3)
        return s.connect_ex((host, port)) == 0


# -- checks ----------------------------------------------------------------------------
def redis_ping(port: int, timeout: float = 0.5) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
            s.sendall(b"PING\r\n")
            return s.recv(16).startswith(b"+PONG")
    except OSError:
        return False


def grpc_serving(target: str, layout: Layout, timeout: float = 1.0) -> str:
    """``ok`` when ``target``'s health service is SERVING, else the reason."""
    from services.common.healthcheck import check_grpc

    host, port = target.rsplit(":", 1)
    try:
        ok, why = check_grpc(host, int(port), timeout=timeout,
                             tls_cert=layout.env_in.get("BREATHVL_TLS_CERT"),
                             tls_ca=layout.env_in.get("BREATHVL_TLS_CA"))
    except OSError as e:
        return str(e)
    return "ok" if ok else why


def worker_registered(layout: Layout) -> str:
    from services.common.healthcheck import check_rq_worker

    ok, why = check_rq_worker(layout.redis_url)
    return "ok" if ok else why


def readyz(layout: Layout, timeout: float = 3.0) -> tuple[int | None, str]:
    """(HTTP status or None, body or reason) of the gateway's ``/readyz``."""
    import ssl

    import httpx

    ca = layout.env_in.get("BREATHVL_TLS_CA")
    # a loopback health check: verified against the CA when there is one
    verify: Any = ssl.create_default_context(cafile=ca) if (layout.tls and ca) else not layout.tls
    try:
        r = httpx.get(f"{layout.rest_url}/readyz", timeout=timeout, verify=verify)
    except httpx.HTTPError as e:
        return None, f"unreachable: {e}"
    return r.status_code, " ".join(r.text.split())[:500]


def check(name: str, layout: Layout) -> str:
    """``ok`` or why ``name`` is not ready (the order of ``ALL``)."""
    if name == "redis":
        return "ok" if redis_ping(layout.port("BREATHVL_STACK_REDIS_PORT")) else "no PONG"
    if name == "worker":
        return worker_registered(layout)
    if name == "gateway":
        status, body = readyz(layout)
        return "ok" if status == 200 else f"/readyz: {status or ''} {body}".strip()
    if name == ENGINE:
        return "ok" if engine_serving(layout) is not None else "not serving yet"
    return grpc_serving(layout.grpc_target(name), layout)


# -- commands --------------------------------------------------------------------------
def cmd_up(layout: Layout, timeout: float, say: Callable[[str], None]) -> int:
    files = pid_files(layout)
    running = [n for n, f in files.items() if f is not None and f.owned()]
    expected = layout.expected()
    if running and set(running) == set(expected):
        say(f"already up ({layout.run}); nothing done")
        return cmd_status(layout, say)
    if running:
        missing = [n for n in expected if n not in running]
        raise StackError(f"partly up: {', '.join(running)} running, "
                         f"{', '.join(missing) or 'nothing else'} not"
                         f"{'' if missing else ' expected'}; run `make down` "
                         "(scripts/stack.py down) first")
    for f in files.values():  # stale pid files of a stack that died
        if f is not None:
            f.path.unlink(missing_ok=True)
    busy = [f"{what} port {p}" for what, p in layout.listening_ports().items()
            if port_in_use("127.0.0.1", p) or port_in_use(layout.host, p)]
    if busy:
        raise StackError(f"in use already: {', '.join(busy)}; stop what holds them or set "
                         "the BREATHVL_*_PORT variables (see scripts/stack.py)")
    for d in (layout.logs, layout.pids, layout.run / "redis"):
        d.mkdir(parents=True, exist_ok=True)
    ensure_token(layout.token_file)

    started: list[PidFile] = []
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def launch(name: str, argv: list[str], env: dict[str, str]) -> None:
        log = layout.logs / f"{name}.log"
        with log.open("ab") as f:
            f.write(f"--- stack up {time.strftime('%Y-%m-%d %H:%M:%S')} ---\n".encode())
            procs[name] = subprocess.Popen(argv, cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                                           stdout=f, stderr=subprocess.STDOUT,
                                           start_new_session=True)
        started.append(PidFile.write(name, layout.pids / f"{name}.pid", procs[name].pid))

    try:
        redis_port = layout.port("BREATHVL_STACK_REDIS_PORT")
        launch("redis", [redis_binary(), "--bind", "127.0.0.1", "--port", str(redis_port),
                         "--dir", str((layout.run / "redis").resolve()),
                         "--appendonly", "yes", "--protected-mode", "yes",
                         "--daemonize", "no", "--logfile", ""], dict(os.environ))
        wait_ready(["redis"], procs, layout, time.monotonic() + 15)
        python = service_python()
        env = layout.service_env()
        vlm_env: dict[str, str] = {}
        if layout.served_vlm:
            launch(ENGINE, layout.engine_argv(python), dict(env))
            wait_ready([ENGINE], procs, layout, time.monotonic() + timeout)
            served = engine_serving(layout)
            assert served is not None  # wait_ready saw it
            vlm_env = {"BREATHVL_SEMANTIC_BACKEND": layout.semantic_backend,
                       "BREATHVL_VLM_MODEL": served[0], "BREATHVL_VLM_BASE_URL": served[1]}
        for name in SERVICES:
            launch(name, [python, "-m", f"services.{name}"],
                   dict(env, BREATHVL_METRICS_PORT=layout.metrics_port(name),
                        **(vlm_env if name == "vlm" else {})))
        wait_ready(list(SERVICES), procs, layout, time.monotonic() + timeout)
    except BaseException:
        stop_processes(started, 5.0, lambda m: None)
        raise
    say(f"up ({layout.run})")
    for f in started:
        say(f"  {f.name:<13} pid {f.pid:<8} {layout.where(f.name)}")
    say(f"  logs          {layout.logs}/")
    say(f"  API token     {layout.token_file.resolve()}")
    say(f"  stop with     make down (python scripts/stack.py down --out {layout.out})")
    return 0


def wait_ready(names: list[str], procs: Mapping[str, subprocess.Popen[bytes]], layout: Layout,
               deadline: float) -> None:
    """Wait until every ``names`` passes :func:`check`; raises StackError naming the
    first process that exited or is still not ready at ``deadline``, with its log."""
    pending = list(names)
    last: dict[str, str] = {}
    while pending:
        for name in list(procs):
            rc = procs[name].poll()
            if rc is not None:
                log = layout.logs / f"{name}.log"
                raise StackError(f"{name} exited with code {rc}; last lines of {log}:\n"
                                 f"{log_tail(log)}")
        for name in list(pending):
            last[name] = check(name, layout)
            if last[name] == "ok":
                pending.remove(name)
            else:
                break  # in order: the gateway is not ready before the services are
        if not pending:
            return
        if time.monotonic() > deadline:
            name = pending[0]
            log = layout.logs / f"{name}.log"
            raise StackError(f"{name} is not ready ({last.get(name, '?')}); last lines of "
                             f"{log}:\n{log_tail(log)}")
        time.sleep(0.3)


def cmd_down(layout: Layout, grace: float, say: Callable[[str], None]) -> int:
    files = [f for n in reversed(KNOWN) if (f := pid_files(layout)[n]) is not None]
    for stray in layout.pids.glob("*.pid") if layout.pids.is_dir() else []:
        if stray.stem not in KNOWN:
            stray.unlink()
    if not files:
        say(f"not running ({layout.run})")
        return 0
    stop_processes(files, grace, say)
    return 0


def cmd_status(layout: Layout, say: Callable[[str], None]) -> int:
    files = pid_files(layout)
    if not any(f is not None and f.owned() for f in files.values()):
        stale = [n for n, f in files.items() if f is not None]
        say(f"not running ({layout.run}); start it with `make up`"
            + (f" (stale pid files of {', '.join(stale)}: make up removes them)"
               if stale else ""))
        return NOT_RUNNING
    healthy = True
    shown = (*ALL[:1], ENGINE, *ALL[1:]) if files[ENGINE] is not None else ALL
    for name in shown:
        f = files[name]
        if f is None:
            state, healthy = "not running", False
        elif f.owned():
            state = f"running, pid {f.pid}"
        else:
            state, healthy = f"not running (stale pid file, pid {f.pid})", False
        say(f"  {name:<13} {state:<28} {layout.where(name)}")
    status, body = readyz(layout)
    say(f"  readyz        {status if status is not None else '-'} {body}")
    return 0 if healthy and status == 200 else 1


def redis_binary() -> str:
    import shutil

    path = shutil.which("redis-server") or ("/usr/bin/redis-server"
                                            if Path("/usr/bin/redis-server").exists() else None)
    if path is None:
        raise StackError("redis-server is not installed: run `make setup` (Debian package "
                         "redis-server)")
    return path


def service_python() -> str:
    venv = REPO / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/stack.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("up", "down", "status", "token"))
    p.add_argument("--out", type=Path, default=Path(os.environ.get("OUT") or "out"),
                   help="output folder (default $OUT or out); the stack lives in OUT/stack")
    p.add_argument("--timeout", type=float,
                   default=float(os.environ.get("BREATHVL_STACK_TIMEOUT") or 120),
                   help="s to wait for /readyz on up (default 120)")
    p.add_argument("--grace", type=float, default=15.0,
                   help="s between SIGTERM and SIGKILL on down (default 15)")
    p.add_argument("--json", action="store_true", help="status: print JSON")
    args = p.parse_args(argv)

    def say(msg: str) -> None:
        print(f"stack: {msg}" if not msg.startswith("  ") else msg, flush=True)

    try:
        layout = Layout.from_env(args.out)
        if args.command == "up":
            return cmd_up(layout, args.timeout, say)
        if args.command == "down":
            return cmd_down(layout, args.grace, say)
        if args.command == "token":
            token = ensure_token(layout.token_file)
            secret = write_compose_secret(token, layout.run / "secrets" / "api-token")
            say(f"API token {token} (for breathvl-client); compose secret {secret}")
            redis_pw = ensure_compose_password(layout.run / "secrets" / "redis-password")
            say(f"Redis password (compose secret) {redis_pw}")
            return 0
        if args.json:
            files = pid_files(layout)
            processes = {n: (f.pid if f is not None and f.owned() else None)
                         for n, f in files.items() if n != ENGINE or f is not None}
            status = readyz(layout)[0] if any(processes.values()) else None
            print(json.dumps({"processes": processes, "readyz": status}, indent=2))
            if not any(processes.values()):
                return NOT_RUNNING
            return 0 if status == 200 else 1
        return cmd_status(layout, say)
    except StackError as e:
        print(f"stack: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
