"""``breathvl vlm serve``: an existing OpenAI-compatible engine on a model folder.

The engine is ``transformers serve`` (the ``vlm`` extra: ``transformers[serving]``),
run as a child process on CPU, pinned to the one model (``--dtype float32``: the
shipped weights are stored as float16 and computed as float32; ``HF_HUB_OFFLINE=1``:
nothing is looked up on the Hub). No server code of ours: this module only starts
it, waits until its ``/health`` answers, prints the line the ``openai`` backend is
configured from, and then stays in the foreground until the engine stops (a SIGTERM
or SIGINT to this process is passed on to it).

**The model id.** ``transformers serve`` answers only for the model it was started
with, under the name it was given; a local model is named by its path. The engine is
therefore started in a folder of its own (under the system's temporary folder) that
holds one symbolic link, :func:`model_id` → the model folder, so that requests send
``model: <model_id>``: the name and version of the model card when the folder has
one (``breathvl-vlm-1.0.0``), else the folder's name. The engine's ``/v1/models``
lists that id.

**What it does not do.** The engine ignores ``response_format`` and ``logprobs``
(it logs "Ignoring unsupported fields"): the answer's JSON validity comes from the
model itself and from the backend's own parsing, and the backend's confidence is
its assumed one (:data:`~breathvl.semantic.openai.ASSUMED_CONFIDENCE`).

The first line on stdout is exactly ``serving MODEL_ID at http://HOST:PORT/v1``; the
engine's own output goes to stderr.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import FrameType

from breathvl.errors import BreathVLError

CARD_FILE = "vlm-card.json"
"""The model card in a model folder (:mod:`breathvl.vlm.card`)."""
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
READY_TIMEOUT_S = 180.0
_ID = re.compile(r"[^A-Za-z0-9._-]+")


class EngineFailed(BreathVLError):
    """The engine cannot be started, or stopped before it was ready."""


def shipped_model_dir() -> Path:
    """The model shipped in the package (``breathvl/vlm/model``)."""
    return Path(str(resources.files("breathvl.vlm") / "model"))


def check_model_dir(model: str | Path) -> Path:
    """``model`` resolved, when it is a folder with a model's ``config.json``; raises
    EngineFailed saying what is missing otherwise."""
    path = Path(model).expanduser().resolve()
    if not path.is_dir():
        raise EngineFailed(f"--model {model}: no such folder")
    missing = [f for f in ("config.json", "model.safetensors") if not (path / f).is_file()]
    if missing:
        raise EngineFailed(f"--model {path} is not a model folder (no {', '.join(missing)}); "
                           "train one with `breathvl vlm train` or `make vlm`")
    return path


def model_id(model_dir: Path) -> str:
    """The name requests send as ``model`` (module docstring)."""
    card = model_dir / CARD_FILE
    if card.is_file():
        try:
            doc = json.loads(card.read_text())
            name, version = str(doc["name"]), str(doc["version"])
            return _ID.sub("-", f"{name}-{version}")
        except (ValueError, KeyError, TypeError):
            pass
    return _ID.sub("-", model_dir.name) or "model"


def check_engine() -> None:
    """Raises EngineFailed when ``transformers serve`` cannot run here."""
    needed = ("torch", "transformers", "fastapi", "uvicorn", "openai")
    missing = [m for m in needed if importlib.util.find_spec(m) is None]
    if missing:
        raise EngineFailed(f"breathvl vlm serve needs the vlm extra ({', '.join(missing)} "
                           "missing): pip install -e '.[vlm]' (make setup installs it)")


@dataclass(frozen=True)
class EngineCommand:
    """How the engine is started: its argument vector, environment and folder."""

    argv: list[str]
    env: dict[str, str]
    cwd: Path
    model_id: str
    url: str


def engine_command(model_dir: Path, host: str, port: int, workdir: Path,
                   threads: int | None = None,
                   environ: dict[str, str] | None = None) -> EngineCommand:
    """The ``transformers serve`` command for ``model_dir``, run in ``workdir`` (which
    gets the link named :func:`model_id`)."""
    mid = model_id(model_dir)
    link = workdir / mid
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(model_dir, target_is_directory=True)
    env = dict(os.environ if environ is None else environ)
    env.update({"HF_HUB_OFFLINE": "1", "HF_HUB_DISABLE_TELEMETRY": "1",
                "TRANSFORMERS_NO_ADVISORY_WARNINGS": "1", "PYTHONUNBUFFERED": "1"})
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    argv = [sys.executable, "-m", "transformers.cli.transformers", "serve", mid,
            "--device", "cpu", "--dtype", "float32", "--host", host, "--port", str(port),
            "--log-level", "warning"]
    shown = f"[{host}]" if ":" in host else host
    return EngineCommand(argv, env, workdir, mid, f"http://{shown}:{port}/v1")


def _healthy(url: str, timeout: float = 1.0) -> bool:
    try:
        with urllib.request.urlopen(url.removesuffix("/v1") + "/health", timeout=timeout) as r:
            return int(r.status) == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def wait_ready(proc: subprocess.Popen[bytes], url: str, timeout: float,
               healthy: Callable[[str], bool] = _healthy) -> None:
    """Wait until the engine's ``/health`` answers 200; raises EngineFailed when it
    exits first or ``timeout`` s pass."""
    deadline = time.monotonic() + timeout
    while True:
        rc = proc.poll()
        if rc is not None:
            raise EngineFailed(f"the engine (transformers serve) exited with code {rc} before "
                               "it was ready; its output is above")
        if healthy(url):
            return
        if time.monotonic() > deadline:
            raise EngineFailed(f"the engine did not answer {url.removesuffix('/v1')}/health "
                               f"within {timeout:g} s")
        time.sleep(0.25)


def _stop(proc: subprocess.Popen[bytes], grace: float = 10.0) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
    return int(proc.wait())


def serve(model: str | Path | None = None, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
          threads: int | None = None, timeout: float = READY_TIMEOUT_S,
          announce: Callable[[str], None] | None = None) -> int:
    """Run the engine on ``model`` (None: the shipped one) until it stops; returns its
    exit code (0 after a SIGTERM or SIGINT that it obeyed).

    ``announce`` gets the line ``serving MODEL_ID at http://HOST:PORT/v1`` once the
    engine is ready (default: printed to stdout and flushed).

    Raises:
        EngineFailed: the vlm extra is missing, ``model`` is not a model folder, the
            engine exits or does not answer before it is ready.
    """
    check_engine()
    model_dir = check_model_dir(model if model is not None else shipped_model_dir())
    if not 0 < port < 65536:
        raise EngineFailed(f"--port must be 1-65535, got {port}")
    say = announce or (lambda line: print(line, flush=True))
    workdir = Path(tempfile.mkdtemp(prefix="breathvl-vlm-"))
    stopping: list[int] = []
    previous: dict[int, object] = {}
    try:
        cmd = engine_command(model_dir, host, port, workdir, threads)
        proc = subprocess.Popen(cmd.argv, cwd=cmd.cwd, env=cmd.env, stdin=subprocess.DEVNULL,
                                stdout=sys.stderr.fileno(), stderr=sys.stderr.fileno())

        def forward(signum: int, _frame: FrameType | None) -> None:
            stopping.append(signum)
            if proc.poll() is None:
                proc.send_signal(signum)

        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, forward)
        try:
            wait_ready(proc, cmd.url, timeout)
        except BaseException:
            _stop(proc)
            if stopping:
                return 0
            raise
        say(f"serving {cmd.model_id} at {cmd.url}")
        rc = proc.wait()
        return 0 if stopping and rc in (0, -signal.SIGTERM, -signal.SIGINT) else int(rc)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)  # type: ignore[arg-type]
        shutil.rmtree(workdir, ignore_errors=True)
