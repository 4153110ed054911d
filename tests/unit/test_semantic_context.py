"""Motion context and history, semantic proposals and the backend registry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from breathvl.airway.map import AirwayMap
from breathvl.errors import BackendUnavailable, BreathVLError, UnknownBackend
from breathvl.geometry import Intrinsics
from breathvl.semantic import (
    MotionContext,
    MotionHistory,
    ProposedLandmark,
    SemanticProposal,
    backend_names,
    make_backend,
    register_backend,
)
from breathvl.semantic import backend as backend_module


def feed(history: MotionHistory, branches: list[str | None]) -> tuple[str, ...]:
    for b in branches:
        history.update(b)
    return history.context().branches


def test_context_text_names_the_branches_oldest_first() -> None:
    assert MotionContext(("Trachea", "RMB", "RIB")).text() == \
        "The scope has passed Trachea → RMB → RIB"
    assert MotionContext(("Trachea",)).text() == "The scope has passed Trachea"
    assert "unknown" in MotionContext().text()


def test_context_current_is_the_last_branch_or_none() -> None:
    assert MotionContext(("Trachea", "LMB")).current == "LMB"
    assert MotionContext().current is None
    assert MotionContext().empty and not MotionContext(("Trachea",)).empty


def test_context_round_trips_through_json() -> None:
    ctx = MotionContext(("RMB", "RIB", "RML"))
    d = json.loads(json.dumps(ctx.to_dict()))
    assert d == {"branches": ["RMB", "RIB", "RML"]}
    assert MotionContext.from_dict(d) == ctx


def test_history_collapses_consecutive_repeats() -> None:
    h = MotionHistory(min_frames=1)
    assert feed(h, ["Trachea", "Trachea", "RMB", "RMB", "RMB"]) == ("Trachea", "RMB")


def test_history_keeps_the_last_three_distinct_branches() -> None:
    h = MotionHistory(min_frames=1)
    assert feed(h, ["Trachea", "RMB", "RIB", "RLL"]) == ("RMB", "RIB", "RLL")


def test_history_counts_a_return_to_a_branch_as_a_new_entry() -> None:
    h = MotionHistory(min_frames=1)
    assert feed(h, ["Trachea", "RMB", "Trachea"]) == ("Trachea", "RMB", "Trachea")


def test_history_ignores_one_frame_flicker_at_a_bifurcation() -> None:
    h = MotionHistory()  # default: 2 consecutive frames
    assert feed(h, ["Trachea", "Trachea", "RMB", "Trachea", "RMB", "Trachea"]) == ("Trachea",)
    assert feed(h, ["RMB", "RMB"]) == ("Trachea", "RMB")


def test_history_needs_min_frames_for_the_first_branch_too() -> None:
    h = MotionHistory(min_frames=3)
    assert feed(h, ["Trachea", "Trachea"]) == ()
    assert feed(h, ["Trachea"]) == ("Trachea",)


def test_history_frame_without_estimate_breaks_the_streak() -> None:
    h = MotionHistory(min_frames=2)
    assert feed(h, ["Trachea", "Trachea", "RMB", None, "RMB"]) == ("Trachea",)
    assert feed(h, ["RMB"]) == ("Trachea", "RMB")


def test_history_reset_forgets_everything() -> None:
    h = MotionHistory(min_frames=1)
    feed(h, ["Trachea", "RMB"])
    h.reset()
    assert h.context() == MotionContext()


@pytest.mark.parametrize("kwargs", [{"size": 0}, {"min_frames": 0}])
def test_history_rejects_nonsense_settings(kwargs: dict[str, int]) -> None:
    with pytest.raises(ValueError):
        MotionHistory(**kwargs)


def proposal(**kw: object) -> SemanticProposal:
    base: dict[str, object] = dict(
        branch="RIB", insertion_depth=0.4, description="In RIB", confidence=0.8, frame=12,
        latency_ms=7.5, backend="atlas",
        landmarks=(ProposedLandmark("RML", 80.0, 120.5), ProposedLandmark("RLL", 101, 90)))
    base.update(kw)
    return SemanticProposal(**base)  # type: ignore[arg-type]


def test_proposal_round_trips_through_json_with_the_shared_field_names() -> None:
    p = proposal()
    d = json.loads(json.dumps(p.to_dict()))
    assert set(d) == {"branch", "insertion_depth", "landmarks", "description", "confidence",
                      "frame", "latency_ms", "backend", "rejected", "branch_posterior",
                      "branch_insertion_depth"}
    assert d["landmarks"][0] == {"name": "RML", "x": 80.0, "y": 120.5}
    assert SemanticProposal.from_dict(d) == p


def test_rejected_proposal_has_no_branch_and_zero_confidence() -> None:
    p = proposal(rejected="server_timeout")
    assert p.branch is None and p.confidence == 0.0
    r = SemanticProposal.rejection("uninformative_depth", frame=3, latency_ms=1.0,
                                   backend="atlas")
    assert r.branch is None and r.rejected == "uninformative_depth" and r.frame == 3
    assert SemanticProposal.from_dict(r.to_dict()) == r


def test_proposal_clips_depth_and_confidence_to_the_unit_interval() -> None:
    p = proposal(insertion_depth=1.2, confidence=-0.1)
    assert p.insertion_depth == 1.0 and p.confidence == 0.0


def test_openai_backend_without_a_server_names_the_settings(
        small_map: AirwayMap, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("BREATHVL_VLM_BASE_URL", "BREATHVL_VLM_MODEL"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(BackendUnavailable, match="BREATHVL_VLM_BASE_URL"):
        make_backend("openai", small_map, Intrinsics.default_bronchoscope())


def test_unknown_backend_lists_the_known_ones(small_map: AirwayMap) -> None:
    with pytest.raises(UnknownBackend) as info:
        make_backend("gpt-omni", small_map, Intrinsics.default_bronchoscope())
    assert isinstance(info.value, BreathVLError)
    assert "atlas" in str(info.value) and "openai" in str(info.value)
    assert {"atlas", "openai"} <= set(backend_names())


def test_registered_backend_is_built_with_the_map_camera_and_options(
        small_map: AirwayMap, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(backend_module, "_REGISTRY", dict(backend_module._REGISTRY))

    class Echo:
        name = "echo"

        def __init__(self, branch: str) -> None:
            self.branch = branch

        def propose(self, frame: np.ndarray, frame_index: int,
                    context: MotionContext | None) -> SemanticProposal:
            return proposal(branch=context.current if context else self.branch,
                            frame=frame_index, backend=self.name)

    register_backend("echo-test", lambda amap, intrinsics, **o: Echo(**o))
    b = make_backend("echo-test", small_map, Intrinsics.default_bronchoscope(),
                     branch="Trachea")
    frame = np.zeros((200, 200, 3), np.uint8)
    assert b.propose(frame, 5, None).branch == "Trachea"
    assert b.propose(frame, 6, MotionContext(("LMB",))).branch == "LMB"
