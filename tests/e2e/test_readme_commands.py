"""The README's main command, run as a user would: `make demo` on the embedded
defaults, into a temporary output folder. The demo starts the stack as local
processes (on free ports here, so that a stack already running is left alone),
tracks the case through the gateway's Track stream with breathvl-client, and stops
the stack again."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from tests.stack.processes import free_port

REPO = Path(__file__).resolve().parents[2]
STACK_PORTS = ("BREATHVL_GRPC_PORT", "BREATHVL_REST_PORT", "BREATHVL_PERCEPTION_PORT",
               "BREATHVL_REGISTRATION_PORT", "BREATHVL_VLM_PORT", "BREATHVL_STACK_REDIS_PORT")


@pytest.mark.slow
def test_make_demo_tracks_the_case_and_writes_metrics_and_report(tmp_path: Path) -> None:
    env = dict(os.environ)
    env.update({var: str(free_port()) for var in STACK_PORTS})
    res = subprocess.run(["make", "demo", f"OUT={tmp_path}"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    case = tmp_path / "demo" / "case"
    labels = (case / "labels.jsonl").read_text().splitlines()
    assert len(labels) == 300
    assert json.loads(labels[0])["branch"] == "Trachea"
    report = (tmp_path / "demo" / "report.html").read_text()
    assert report.count("<img") >= 3 and "data:image/png;base64," in report
    assert "demo: open" in res.stdout
    # the case was tracked and its metrics printed
    metrics = json.loads((tmp_path / "demo" / "result" / "metrics.json").read_text())
    assert metrics["frames_total"] == 300 and metrics["ate_trans_mm"] is not None
    assert "ATE translation" in res.stdout
    poses = (tmp_path / "demo" / "result" / "poses.tum").read_text().splitlines()
    assert len([ln for ln in poses if not ln.startswith("#")]) == 300
    # ... through the stack: the client's summary of the Track stream, every frame
    # sent and tracked, and the stack stopped afterwards
    summary = json.loads((tmp_path / "demo" / "result" / "track.json").read_text())
    assert summary["frames_sent"] == 300 and summary["frames"] == 300
    assert summary["gateway"] == f"127.0.0.1:{env['BREATHVL_GRPC_PORT']}"
    assert summary["frames_dropped"] == 0
    assert (tmp_path / "stack" / "logs" / "gateway.log").stat().st_size > 0
    assert not list((tmp_path / "stack" / "pids").glob("*.pid"))
