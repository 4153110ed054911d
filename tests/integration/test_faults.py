"""Faults under load: while three live ``Track`` sessions stream at 15 fps and a QA
job runs, each process of the stack is SIGKILLed and restarted in turn (perception,
registration, vlm, gateway, worker, redis-server with AOF). The scenario is
bench/faults.py's (which measures what each kill costs); this test checks what must
hold after every kill:

- the running sessions go on (held frames allowed while a stage restarts, their
  statuses naming the stage), and are tracked with status ok again; a gateway kill
  ends the streams, and new sessions opened after its restart are tracked;
- ``/readyz`` is green again;
- the job interrupted by the worker kill ends ``finished`` after its retry, or
  ``failed`` with the reason, never stuck ``started``;
- the map and the finished jobs are still there after the redis-server restart.

About 3-4 minutes on a quiet 2-core machine.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.faults import ORDER, Outcome, Row, run_scenario
from breathvl.tracking.status import FrameState, FrameStatus
from services.common.jobs import ABANDONED_ERROR

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def outcome(tracking_case: Path, tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    # the waits for recovery end when it comes: generous bounds cost a quiet machine nothing
    return run_scenario(tmp_path_factory.mktemp("faults"), tracking_case, sessions=3,
                        fps=15.0, settle_s=2.0, recover_timeout_s=180.0, say=lambda m: None)


def killed(outcome: Outcome) -> list[Row]:
    return [r for r in outcome.rows if r.process != "none"]


def test_every_process_was_killed_once_in_order(outcome: Outcome) -> None:
    assert [r.process for r in outcome.rows] == ["none", *ORDER]


def test_sessions_are_tracked_with_status_ok_again_after_every_kill(outcome: Outcome) -> None:
    for r in killed(outcome):
        assert r.tracked_again_s is not None, f"{r.process}: no ok pose after the kill: {r}"
        assert r.ready_again_s is not None, f"{r.process}: /readyz not green again: {r}"


def test_only_a_gateway_kill_ends_the_streams(outcome: Outcome) -> None:
    for r in outcome.rows:
        if r.process == "gateway":
            assert r.ends and "OK" not in r.ends, r
        else:
            assert r.ends == [], f"{r.process} kill ended a stream: {r}"


def test_held_frames_name_the_stage_that_restarts(outcome: Outcome) -> None:
    assert outcome.bad_statuses == [], outcome.bad_statuses[:10]
    for r in outcome.rows:
        for text in r.statuses:
            status = FrameStatus.parse(text)
            if status.state is FrameState.HELD and r.process in ("perception", "registration"):
                assert status.reason in (f"{r.process}-unavailable", "no-structure"), (r, text)


def test_the_interrupted_job_is_retried_or_failed_with_its_reason(outcome: Outcome) -> None:
    doc = outcome.jobs["interrupted"]
    assert doc["status"] in ("finished", "failed"), doc
    if doc["status"] == "failed":
        assert doc["error"] == ABANDONED_ERROR, doc
    assert outcome.jobs["first"]["status"] == "finished", outcome.jobs["first"]


def test_maps_and_finished_jobs_survive_the_redis_restart(outcome: Outcome) -> None:
    assert outcome.maps_after_redis == 1
    redis_row = next(r for r in outcome.rows if r.process == "redis-server")
    assert "'?'" not in redis_row.notes and "HTTP 404" not in redis_row.notes, redis_row
    assert outcome.jobs["first"]["results"], "the finished job's results are listed"
