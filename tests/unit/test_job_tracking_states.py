"""A QA job's frames per tracking state, as ``GET /v1/jobs/{id}`` reads them from the
job's ``track.json``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.gateway.rest.jobs import JobOut, _tracking_states


@pytest.mark.parametrize("content, expected", [
    ({"frames": 5, "tracking_states": {"tracking": 3, "uncertain": 1, "lost": 1}},
     {"tracking": 3, "uncertain": 1, "lost": 1}),
    ({"frames": 5, "tracking_states": None}, None),
    ({"frames": 5}, None),
    (["not", "a", "summary"], None),
])
def test_tracking_states_come_from_track_json(tmp_path: Path, content: object,
                                              expected: dict[str, int] | None) -> None:
    path = tmp_path / "track.json"
    path.write_text(json.dumps(content))
    assert _tracking_states(path) == expected


def test_a_missing_or_broken_track_json_has_no_states(tmp_path: Path) -> None:
    assert _tracking_states(tmp_path / "track.json") is None
    (tmp_path / "track.json").write_text("{not json")
    assert _tracking_states(tmp_path / "track.json") is None


def test_the_job_schema_documents_the_states() -> None:
    field = JobOut.model_json_schema()["properties"]["tracking_states"]
    assert "tracking, uncertain, lost" in field["description"]
