"""What the tracker says about a frame's reliability, written down: the
``frames.jsonl`` fields (``tracking_state``, ``confidence``, ``position_spread_mm``),
the counts per state in ``track.json``, and ``breathvl track``'s start options."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from breathvl.cli import main
from breathvl.geometry import Pose
from breathvl.io.case import (
    TRACKING_STATES,
    FrameEstimate,
    TrackingStateName,
    count_tracking_states,
)
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.quality import TrackingQuality, TrackingState
from breathvl.tracking.run import TrackSummary, frame_estimate
from breathvl.tracking.status import OK
from breathvl.tracking.tracker import FrameUpdate


def _update(quality: TrackingQuality | None, proposal: SemanticProposal | None = None
            ) -> FrameUpdate:
    return FrameUpdate(frame=3, timestamp=0.2, pose=Pose(np.eye(3), np.zeros(3)), branch="RMB",
                       insertion_depth=0.5, semantic_valid=True, cost=1.5,
                       timing_ms={"frame": 2.0}, status=OK, proposal=proposal, quality=quality)


def test_the_three_states_are_the_trackers() -> None:
    assert TRACKING_STATES == tuple(s.value for s in TrackingState)


def test_frame_record_carries_the_quality_of_the_update() -> None:
    rec = frame_estimate(_update(TrackingQuality(TrackingState.UNCERTAIN, 0.4, 12.0)))
    assert (rec.tracking_state, rec.confidence, rec.position_spread_mm) == ("uncertain", 0.4,
                                                                            12.0)
    line = FrameEstimate.model_validate_json(rec.model_dump_json())
    assert line == rec


def test_frame_record_of_a_method_without_quality_has_nulls() -> None:
    posterior = {"RMB": 0.9, "Trachea": 0.1}
    p = SemanticProposal("RMB", 0.5, (), "", 0.9, 2, 1.0, "atlas", branch_posterior=posterior)
    rec = frame_estimate(_update(None, p))
    d = rec.model_dump()
    assert (d["tracking_state"], d["confidence"], d["position_spread_mm"]) == (None, None, None)
    assert d["proposal"]["branch_posterior"] == posterior


def test_an_older_frames_jsonl_line_without_the_fields_still_reads() -> None:
    rec = FrameEstimate.model_validate_json('{"t": 0.0, "frame": 0, "branch": "Trachea"}')
    assert rec.tracking_state is None and rec.confidence is None


@pytest.mark.parametrize("fields", [{"tracking_state": "found"}, {"confidence": 1.5},
                                    {"confidence": -0.1}, {"position_spread_mm": -1.0}])
def test_frame_record_refuses_values_outside_the_contract(fields: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        FrameEstimate(t=0.0, frame=0, **fields)  # type: ignore[arg-type]


def test_count_tracking_states_lists_every_state_or_none() -> None:
    states: list[TrackingStateName | None] = ["lost", "tracking", "tracking", None]
    recs = [FrameEstimate(t=0.0, frame=i, tracking_state=s) for i, s in enumerate(states)]
    assert count_tracking_states(recs) == {"tracking": 2, "uncertain": 0, "lost": 1}
    assert list(count_tracking_states(recs) or {}) == list(TRACKING_STATES)
    assert count_tracking_states([FrameEstimate(t=0.0, frame=0)]) is None


def test_summary_prints_the_frames_per_state_when_there_are_states() -> None:
    base = dict(method="m", frames=3, semantic_valid=0, proposals=0, held=0,
                timing_ms={"frame": {"p50": 1.0, "p95": 2.0, "mean": 1.0}}, fps=10.0,
                wall_s=0.3, metrics=None)
    lines = TrackSummary(**base, tracking_states={"tracking": 2, "uncertain": 0,  # type: ignore[arg-type]
                                                  "lost": 1}).describe()
    assert "frames per tracking state: tracking 2, uncertain 0, lost 1" in lines
    assert not any("tracking state" in ln for ln in TrackSummary(**base).describe())  # type: ignore[arg-type]


@pytest.mark.parametrize("args, words", [
    (["--start-depth", "0.5"], "--start-depth needs --start-branch"),
    (["--start-branch", "RMB", "--start-depth", "1.5"],
     r"--start-depth: start insertion depth must be in \[0, 1\], got 1.5"),
])
def test_track_start_options_are_checked_before_tracking(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str],
        words: str) -> None:
    rc = main(["track", "--case", str(tmp_path / "none"), "--method", "fam", "--out",
               str(tmp_path / "out"), *args])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("breathvl: error: ") and re.search(words, err), err
