"""Late proposals in the place belief (``BeliefSettings.max_lag_frames``): a proposal
is evidence about the frame it was made from, applied there, with the frames since
replayed on top. On the Y airway of tests/conftest.py: the trachea's 21 places are
2 mm apart, arclength 0..40 mm from the top."""

from __future__ import annotations

import numpy as np

from breathvl.airway.tree import CenterlineTree
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.belief import BeliefSettings, PlaceBelief


def _proposal(frame: int, branch: str, depth: float) -> SemanticProposal:
    return SemanticProposal(branch=branch, insertion_depth=depth, landmarks=(),
                            description="", confidence=0.9, frame=frame, latency_ms=1.0,
                            backend="test", branch_posterior={branch: 1.0},
                            branch_insertion_depth={branch: depth})


def _at(b: PlaceBelief, tree: CenterlineTree, arclength_mm: float) -> None:
    """All the belief on the trachea's place at ``arclength_mm``."""
    on = np.flatnonzero(b.branch_index == tree.index("Trachea"))
    p = np.zeros(b.size)
    p[on[int(round(arclength_mm / 2.0))]] = 1.0
    b.probability = p
    b.forget_frames()


def _mode_arclength(b: PlaceBelief) -> float:
    return float(b.arclength[int(np.argmax(b.probability))])


def _walk(b: PlaceBelief, frames: range, advance_mm: float, sigma_mm: float = 1.0) -> None:
    for i in frames:
        b.begin_frame(i)
        b.predict_advance(advance_mm, sigma_mm)


def test_a_late_proposal_is_applied_where_the_scope_was_and_carried_forward(
        small_tree: CenterlineTree) -> None:
    """The scope starts 10 mm down the trachea and advances 2 ± 3 mm a frame. Frame 0's
    proposal (made there: 12 mm after its frame's advance, depth 12/40 = 0.3) arrives
    at frame 8, when the scope is at 28 mm. Applied where it was made, it confirms
    the track, and the belief stays at 28 mm; applied to frame 8, it drags the belief
    back toward 12 mm."""
    late = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=30))
    now = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=0))
    for b in (late, now):
        _at(b, small_tree, 10.0)
        _walk(b, range(0, 9), 2.0, 3.0)
        assert _mode_arclength(b) == 28.0
    for b in (late, now):
        b.observe_proposal(_proposal(0, "Trachea", 12.0 / 40.0))
    assert _mode_arclength(late) == 28.0
    assert _mode_arclength(now) <= 20.0


def test_the_replay_is_the_evidence_then_the_same_steps(small_tree: CenterlineTree) -> None:
    """Hand-worked: the result equals applying the proposal at frame 2's end and then
    frames 3..5's steps (an advance, and a flatten on frame 4) by hand."""
    b = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=10))
    ref = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=0))
    for x in (b, ref):
        _at(x, small_tree, 4.0)
    proposal = _proposal(2, "Trachea", 0.25)
    for i in range(6):
        for x in (b, ref):
            x.begin_frame(i)
            x.predict_advance(1.5, 1.0)
            if i == 4:
                x.flatten(0.1)
        if i == 2:
            ref.observe_proposal(proposal)   # the proposal in its own frame, at once
    b.observe_proposal(proposal)             # the same proposal, three frames late
    np.testing.assert_allclose(b.probability, ref.probability, rtol=0, atol=1e-15)


def test_a_proposal_older_than_the_record_or_of_the_current_frame_applies_now(
        small_tree: CenterlineTree) -> None:
    for frame in (0, 5):  # 0: 5 frames back with a record of 2; 5: the current frame
        b = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=2))
        ref = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=0))
        for x in (b, ref):
            _at(x, small_tree, 10.0)
            _walk(x, range(0, 6), 2.0)
            x.observe_proposal(_proposal(frame, "Trachea", 0.3))
        np.testing.assert_array_equal(b.probability, ref.probability)


def test_a_new_stream_or_a_reset_forgets_the_record(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=10))
    _at(b, small_tree, 10.0)
    _walk(b, range(0, 4), 2.0)
    b.begin_frame(0)  # not after frame 3: a new stream of frames
    b.predict_advance(2.0, 1.0)
    before = b.probability.copy()
    b.observe_proposal(_proposal(1, "Trachea", 0.3))  # frame 1 of the old stream
    expected = before * b.proposal_likelihood(_proposal(1, "Trachea", 0.3))
    np.testing.assert_allclose(b.probability, expected / expected.sum(), atol=1e-15)
    b.reset()
    b.begin_frame(1)
    b.predict_advance(2.0, 1.0)
    before = b.probability.copy()
    b.observe_proposal(_proposal(0, "Trachea", 0.3))  # frame 0 is before the reset
    expected = before * b.proposal_likelihood(_proposal(0, "Trachea", 0.3))
    np.testing.assert_allclose(b.probability, expected / expected.sum(), atol=1e-15)


def test_a_proposal_one_or_two_frames_late_applies_now(small_tree: CenterlineTree) -> None:
    """Below ``min_lag_frames`` (3) the proposal is applied to the current frame,
    as with no record at all."""
    for lag in (1, 2):
        b = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=10, min_lag_frames=3))
        ref = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=0))
        for x in (b, ref):
            _at(x, small_tree, 10.0)
            _walk(x, range(0, 6), 2.0, 3.0)
            x.observe_proposal(_proposal(5 - lag, "Trachea", 0.3))
        np.testing.assert_array_equal(b.probability, ref.probability)
    b = PlaceBelief(small_tree, BeliefSettings(max_lag_frames=10, min_lag_frames=3))
    _at(b, small_tree, 10.0)
    _walk(b, range(0, 6), 2.0, 3.0)
    b.observe_proposal(_proposal(2, "Trachea", 0.3))  # 3 frames: replayed
    assert not np.array_equal(b.probability, ref.probability)
