"""``breathvl`` and ``breathvl-client`` on a stdout whose reader went away
(``breathvl eval | head``): each command ends quietly, no BrokenPipe traceback nor
"Exception ignored" line on stderr, with exit code 141 (128 + SIGPIPE).

Each command runs in a subprocess whose stdout is a pipe the test closes before the
command writes anything, so that its first write (or the flush at its end) meets a
pipe without a reader: the earliest a ``head`` can go away, and deterministic.
"""

from __future__ import annotations

import http.server
import json
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.unit.test_evaluate import _write_case_folder, _write_result_folder

REPO = Path(__file__).resolve().parents[2]


def run_with_closed_stdout(module: str, *args: str, env: dict[str, str] | None = None
                           ) -> subprocess.CompletedProcess[str]:
    """``python -m module args`` with stdout a pipe closed at once by its reader."""
    proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    assert proc.stdout is not None
    proc.stdout.close()  # the reader goes away before the first line
    _, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, "", err)


@pytest.mark.parametrize("args", [["--help"], ["eval", "--help"], ["camera", "--help"]])
def test_breathvl_help_on_a_closed_stdout_ends_quietly(args: list[str]) -> None:
    res = run_with_closed_stdout("breathvl.cli", *args)
    assert (res.returncode, res.stderr) == (141, "")


def test_breathvl_eval_into_a_closed_pipe_ends_quietly_with_141(tmp_path: Path) -> None:
    case = _write_case_folder(tmp_path / "case")
    result = _write_result_folder(tmp_path / "res")
    res = run_with_closed_stdout("breathvl.cli", "eval", "--case", str(case),
                                 "--result", str(result))
    assert (res.returncode, res.stderr) == (141, "")
    assert json.loads((result / "metrics.json").read_text())["frames_evaluated"] == 3


@pytest.fixture
def patients_api() -> Iterator[int]:
    """A REST stand-in on a free loopback port answering GET /v1/patients."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            body = json.dumps({"patients": [{"patient_id": f"P{i}", "version": 1}
                                            for i in range(50)]}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: Any) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server.server_address[1]
    server.shutdown()
    server.server_close()


@pytest.mark.parametrize("args", [["--help"], ["track", "--help"]])
def test_client_help_on_a_closed_stdout_ends_quietly(args: list[str]) -> None:
    res = run_with_closed_stdout("breathvl_client.cli", *args)
    assert (res.returncode, res.stderr) == (141, "")


def test_client_patients_list_into_a_closed_pipe_ends_quietly_with_141(
        patients_api: int) -> None:
    env = dict(os.environ, BREATHVL_REST=f"http://127.0.0.1:{patients_api}",
               BREATHVL_API_TOKEN="t")
    res = run_with_closed_stdout("breathvl_client.cli", "patients", "list", env=env)
    assert (res.returncode, res.stderr) == (141, "")
