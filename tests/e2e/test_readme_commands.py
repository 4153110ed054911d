"""The README's main command, run as a user would: `make demo` on the embedded
defaults, into a temporary output folder."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_make_demo_tracks_the_case_and_writes_metrics_and_report(tmp_path: Path) -> None:
    env = dict(os.environ)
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
