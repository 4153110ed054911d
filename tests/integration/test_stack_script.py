"""``scripts/stack.py`` (``make up``, ``make down``, ``make status``): the stack as
local processes, on free loopback ports, into a temporary OUT.

The tests marked slow start the real services; the others check the pid-file
safety of ``down`` and the refusals of ``up`` with stand-in processes.
"""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.stack.processes import free_port

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "stack.py"
sys.path.insert(0, str(REPO / "scripts"))

import stack  # noqa: E402  (scripts/stack.py)
import stack_processes  # noqa: E402  (scripts/stack_processes.py)


@pytest.fixture
def stack_env() -> dict[str, str]:
    env = dict(os.environ)
    for var in stack.PORT_DEFAULTS:
        env[var] = str(free_port())
    env.pop("BREATHVL_API_TOKEN", None)
    env["BREATHVL_LOG_LEVEL"] = "INFO"
    return env


def run(env: dict[str, str], *args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def alive(pid: int) -> bool:
    return stack_processes.proc_start_time(pid) is not None


@pytest.fixture
def stand_ins() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Processes a test starts; each is killed at the end if still there."""
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()
        if p.stdout is not None:
            p.stdout.close()


def stand_in(procs: list[subprocess.Popen[bytes]], marker: str,
             ignore_term: bool = False) -> subprocess.Popen[bytes]:
    """A sleeping python whose command line carries ``marker`` (e.g.
    ``services.gateway``), in its own session as ``up`` starts them; returned once it
    says it is ready (with ``ignore_term``, once SIGTERM is ignored: on a loaded
    machine a signal may otherwise come first)."""
    code = ("import signal, time\n"
            + ("signal.signal(signal.SIGTERM, signal.SIG_IGN)\n" if ignore_term else "")
            + "print('ready', flush=True)\n"
            + "time.sleep(600)\n")  # killed at the end of the test
    p = subprocess.Popen([sys.executable, "-c", code, marker], start_new_session=True,
                         stdout=subprocess.PIPE)
    procs.append(p)
    assert p.stdout is not None and p.stdout.readline() == b"ready\n"
    return p


def test_token_is_created_once_with_mode_600(tmp_path: Path) -> None:
    path = tmp_path / "stack" / "api-token"
    stack.ensure_token(path)
    first = path.read_text()
    assert len(first.strip()) >= 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    stack.ensure_token(path)
    assert path.read_text() == first


def test_token_command_writes_the_compose_secret_readable_in_a_private_folder(
        tmp_path: Path, stack_env: dict[str, str]) -> None:
    res = run(stack_env, "token", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    token = tmp_path / "stack" / "api-token"
    secret = tmp_path / "stack" / "secrets" / "api-token"
    assert secret.read_text() == token.read_text()
    assert stat.S_IMODE(token.stat().st_mode) == 0o600
    assert stat.S_IMODE(secret.stat().st_mode) == 0o644  # the containers' uid reads it
    assert stat.S_IMODE(secret.parent.stat().st_mode) == 0o700


def test_the_served_atlas_switch_fuses_the_engine_with_the_atlas(tmp_path: Path) -> None:
    fused = stack.Layout.from_env(tmp_path, {"BREATHVL_STACK_VLM": "served+atlas"})
    assert fused.served_vlm and fused.expected() == ("redis", "vlm-engine", *stack.SERVICES)
    assert fused.semantic_backend == "atlas+openai"
    assert stack.Layout.from_env(tmp_path, {"BREATHVL_STACK_VLM": "served"}
                                 ).semantic_backend == "openai"
    assert stack.Layout.from_env(tmp_path, {}).semantic_backend == "atlas"
    with pytest.raises(stack.StackError, match="served\\+atlas"):
        stack.Layout.from_env(tmp_path, {"BREATHVL_STACK_VLM": "fused"})


def test_the_served_vlm_switch_adds_the_engine_before_the_services(tmp_path: Path) -> None:
    atlas = stack.Layout.from_env(tmp_path, {})
    assert not atlas.served_vlm and atlas.expected() == stack.ALL
    assert "vlm engine" not in atlas.listening_ports()
    served = stack.Layout.from_env(tmp_path, {"BREATHVL_STACK_VLM": "served",
                                              "BREATHVL_STACK_VLM_ENGINE_PORT": "8123",
                                              "BREATHVL_STACK_VLM_MODEL_DIR": "/m",
                                              "BREATHVL_STACK_VLM_THREADS": "1"})
    assert served.expected() == ("redis", "vlm-engine", *stack.SERVICES)
    assert served.listening_ports()["vlm engine"] == 8123
    argv = served.engine_argv("py")
    assert argv == ["py", "-m", "breathvl.cli", "vlm", "serve", "--host", "127.0.0.1",
                    "--port", "8123", "--model", "/m", "--threads", "1"]
    assert stack_processes.command_matches("vlm-engine", argv)
    assert not stack_processes.command_matches("vlm-engine", ["py", "-m", "services.vlm"])
    with pytest.raises(stack.StackError, match="BREATHVL_STACK_VLM='gpu'"):
        stack.Layout.from_env(tmp_path, {"BREATHVL_STACK_VLM": "gpu"})


def test_the_engine_is_ready_once_its_log_has_the_serving_line_of_this_start(
        tmp_path: Path) -> None:
    layout = stack.Layout.from_env(tmp_path, {"BREATHVL_STACK_VLM": "served"})
    log = layout.logs / "vlm-engine.log"
    assert stack.engine_serving(layout) is None and stack.check("vlm-engine", layout) != "ok"
    log.parent.mkdir(parents=True)
    log.write_text("--- stack up 2025-01-01 00:00:00 ---\nserving old-1 at "
                   "http://127.0.0.1:8000/v1\n--- stack up 2025-01-02 00:00:00 ---\n"
                   "INFO: loading\n")
    assert stack.engine_serving(layout) is None  # the line of an earlier start is not this one
    with log.open("a") as f:
        f.write("serving breathvl-vlm-1.0.0 at http://127.0.0.1:8000/v1\nINFO: 200 OK\n")
    assert stack.engine_serving(layout) == ("breathvl-vlm-1.0.0", "http://127.0.0.1:8000/v1")
    assert stack.check("vlm-engine", layout) == "ok"
    assert layout.where("vlm-engine") == "http://127.0.0.1:8000/v1 (model breathvl-vlm-1.0.0)"


def test_down_stops_the_process_it_started_and_removes_the_pid_file(
        tmp_path: Path, stack_env: dict[str, str],
        stand_ins: list[subprocess.Popen[bytes]]) -> None:
    p = stand_in(stand_ins, "services.gateway")
    pids = tmp_path / "stack" / "pids"
    stack.PidFile.write("gateway", pids / "gateway.pid", p.pid)
    res = run(stack_env, "down", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    assert p.wait(timeout=10) == -signal.SIGTERM
    assert "gateway: stopped" in res.stdout
    assert not (pids / "gateway.pid").exists()


def test_down_kills_a_process_that_ignores_sigterm_after_the_grace(
        tmp_path: Path, stack_env: dict[str, str],
        stand_ins: list[subprocess.Popen[bytes]]) -> None:
    p = stand_in(stand_ins, "services.worker", ignore_term=True)
    stack.PidFile.write("worker", tmp_path / "stack" / "pids" / "worker.pid", p.pid)
    res = run(stack_env, "down", "--out", str(tmp_path), "--grace", "1")
    assert res.returncode == 0, res.stderr
    assert p.wait(timeout=10) == -signal.SIGKILL
    assert "still running after 1 s, killing" in res.stdout


def test_down_leaves_alone_a_pid_that_is_now_another_program(
        tmp_path: Path, stack_env: dict[str, str],
        stand_ins: list[subprocess.Popen[bytes]]) -> None:
    other = stand_in(stand_ins, "not-a-breathvl-service")
    pids = tmp_path / "stack" / "pids"
    stack.PidFile.write("gateway", pids / "gateway.pid", other.pid)
    reused = stand_in(stand_ins, "services.vlm")  # the right name, another start time
    (pids / "vlm.pid").write_text(f"{reused.pid}\n1\n")
    res = run(stack_env, "down", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    time.sleep(0.3)
    assert other.poll() is None and reused.poll() is None
    assert "gateway: not running" in res.stdout and "vlm: not running" in res.stdout
    assert not list(pids.glob("*.pid"))


def test_down_with_nothing_up_says_so(tmp_path: Path, stack_env: dict[str, str]) -> None:
    res = run(stack_env, "down", "--out", str(tmp_path))
    assert res.returncode == 0 and "not running" in res.stdout


def test_status_with_nothing_up_says_so_and_exits_3(tmp_path: Path,
                                                   stack_env: dict[str, str]) -> None:
    res = run(stack_env, "status", "--out", str(tmp_path))
    assert res.returncode == stack.NOT_RUNNING == 3
    assert res.stdout == f"stack: not running ({tmp_path / 'stack'}); start it with `make up`\n"
    as_json = run(stack_env, "status", "--out", str(tmp_path), "--json")
    assert as_json.returncode == 3 and '"readyz": null' in as_json.stdout


def test_make_status_with_nothing_up_exits_0_without_makes_error_line(
        tmp_path: Path, stack_env: dict[str, str]) -> None:
    """`make status` on a stopped stack answers, and make does not end in
    `make: *** [...] Error 1` (BIN points make at this interpreter's folder)."""
    res = subprocess.run(["make", "-s", "status", f"OUT={tmp_path}",
                          f"BIN={Path(sys.executable).parent}"], cwd=REPO, env=stack_env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "not running" in res.stdout and "Error" not in res.stderr and res.stderr == ""


def test_status_of_a_partly_up_stack_exits_1(tmp_path: Path, stack_env: dict[str, str],
                                            stand_ins: list[subprocess.Popen[bytes]]) -> None:
    p = stand_in(stand_ins, "services.gateway")
    stack.PidFile.write("gateway", tmp_path / "stack" / "pids" / "gateway.pid", p.pid)
    res = run(stack_env, "status", "--out", str(tmp_path))
    assert res.returncode == 1 and f"running, pid {p.pid}" in res.stdout


def test_up_refuses_ports_in_use_and_starts_nothing(tmp_path: Path,
                                                    stack_env: dict[str, str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", int(stack_env["BREATHVL_REST_PORT"])))
        s.listen()
        res = run(stack_env, "up", "--out", str(tmp_path))
    assert res.returncode == 1
    assert f"gateway REST port {stack_env['BREATHVL_REST_PORT']}" in res.stderr
    assert not list(tmp_path.rglob("*.pid"))


@pytest.mark.slow
def test_up_names_the_service_that_failed_shows_its_log_and_stops_the_rest(
        tmp_path: Path, stack_env: dict[str, str]) -> None:
    stack_env["BREATHVL_MAP_CACHE_SIZE"] = "0"  # registration refuses it (>= 1)
    res = run(stack_env, "up", "--out", str(tmp_path), "--timeout", "120")
    assert res.returncode == 1
    assert "stack: error: registration exited with code" in res.stderr
    assert "BREATHVL_MAP_CACHE_SIZE" in res.stderr  # the tail of registration.log: one line
    assert "Traceback (most recent call last)" not in res.stderr.split("last lines of")[0]
    assert not list((tmp_path / "stack" / "pids").glob("*.pid"))
    for var in ("BREATHVL_STACK_REDIS_PORT", "BREATHVL_PERCEPTION_PORT", "BREATHVL_VLM_PORT"):
        with socket.socket() as s:  # everything it started is gone: the ports are free
            assert s.connect_ex(("127.0.0.1", int(stack_env[var]))) != 0


@pytest.mark.slow
def test_up_readyz_status_down_leaves_no_process(tmp_path: Path,
                                                 stack_env: dict[str, str]) -> None:
    try:
        res = run(stack_env, "up", "--out", str(tmp_path), "--timeout", "180")
        assert res.returncode == 0, res.stdout + res.stderr
        assert "gateway" in res.stdout and "(/docs)" in res.stdout
        pids = {p.stem: int(p.read_text().split()[0])
                for p in (tmp_path / "stack" / "pids").glob("*.pid")}
        assert sorted(pids) == sorted(stack.ALL)
        r = httpx.get(f"http://127.0.0.1:{stack_env['BREATHVL_REST_PORT']}/readyz", timeout=5)
        assert r.status_code == 200
        token = tmp_path / "stack" / "api-token"
        assert stat.S_IMODE(token.stat().st_mode) == 0o600
        assert (tmp_path / "stack" / "logs" / "gateway.log").stat().st_size > 0
        st = run(stack_env, "status", "--out", str(tmp_path))
        assert st.returncode == 0 and "readyz        200" in st.stdout
        again = run(stack_env, "up", "--out", str(tmp_path))
        assert again.returncode == 0 and "already up" in again.stdout
        assert {p.stem: int(p.read_text().split()[0])
                for p in (tmp_path / "stack" / "pids").glob("*.pid")} == pids
    finally:
        down = run(stack_env, "down", "--out", str(tmp_path))
    assert down.returncode == 0, down.stderr
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [n for n, pid in pids.items() if alive(pid)]
    assert not list((tmp_path / "stack" / "pids").glob("*.pid"))
    assert run(stack_env, "status", "--out", str(tmp_path)).returncode == stack.NOT_RUNNING


@pytest.mark.slow
def test_up_with_the_served_vlm_points_the_vlm_service_at_the_engine(
        tmp_path: Path, stack_env: dict[str, str]) -> None:
    """BREATHVL_STACK_VLM=served: the engine runs the shipped model, /readyz says the
    openai backend answers with it, and down stops the engine too."""
    pytest.importorskip("transformers", reason="the vlm extra is not installed: "
                                               "pip install -e '.[vlm]'")
    stack_env.update(BREATHVL_STACK_VLM="served",
                     BREATHVL_STACK_VLM_ENGINE_PORT=str(free_port()),
                     BREATHVL_STACK_VLM_THREADS="1")
    pids: dict[str, int] = {}
    try:
        res = run(stack_env, "up", "--out", str(tmp_path), "--timeout", "240")
        assert res.returncode == 0, res.stdout + res.stderr
        assert "vlm-engine" in res.stdout and "(model breathvl-vlm-1.0.0)" in res.stdout
        pids = {p.stem: int(p.read_text().split()[0])
                for p in (tmp_path / "stack" / "pids").glob("*.pid")}
        assert sorted(pids) == sorted((*stack.ALL, "vlm-engine"))
        r = httpx.get(f"http://127.0.0.1:{stack_env['BREATHVL_REST_PORT']}/readyz", timeout=10)
        assert r.status_code == 200, r.text
        port = stack_env["BREATHVL_STACK_VLM_ENGINE_PORT"]
        assert r.json()["semantic"] == {
            "backend": "openai", "model": "breathvl-vlm-1.0.0",
            "base_url": f"http://127.0.0.1:{port}/v1", "prompt": "brea-vl-v1",
            "model_server": "ok"}
        st = run(stack_env, "status", "--out", str(tmp_path))
        assert st.returncode == 0 and "vlm-engine" in st.stdout, st.stdout
    finally:
        down = run(stack_env, "down", "--out", str(tmp_path))
    assert down.returncode == 0, down.stderr
    deadline = time.monotonic() + 15
    while any(alive(pid) for pid in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [n for n, pid in pids.items() if alive(pid)]
