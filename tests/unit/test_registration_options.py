"""One place per registration default, and the frame status's text form."""

from __future__ import annotations

import pytest

from breathvl.registration.optimizer import (
    OPTIMIZERS,
    BatchedPatternSearch,
    PowellOptimizer,
    optimizer_for,
)
from breathvl.registration.options import DEFAULT_REGISTRATION, OPTIMIZER_NAMES, RegistrationOptions
from breathvl.tracking.run import TrackOptions
from breathvl.tracking.status import OK, SEMANTIC_ONLY, FrameState, FrameStatus, is_held
from breathvl.tracking.tracker import TrackerSettings


def test_the_registration_defaults_are_the_papers_budget() -> None:
    assert DEFAULT_REGISTRATION == RegistrationOptions(
        optimizer="powell", max_evaluations=60, render_width=24, reorient_rolls=12,
        depth_sampling="area")


def test_an_unknown_depth_sampling_is_refused_with_the_known_ones() -> None:
    with pytest.raises(ValueError, match="unknown depth sampling 'nearest'; known: area, center"):
        RegistrationOptions(depth_sampling="nearest")


def test_the_navigator_samples_at_the_rays_and_the_papers_methods_by_area() -> None:
    from breathvl.tracking.methods import get_method

    settings = TrackerSettings()
    _, nav = get_method("navigator").registration(settings)
    _, paper = get_method("breath-vl").registration(settings)
    assert (nav.depth_sampling, nav.render_width) == ("center", 16)
    assert paper.depth_sampling == "area" and paper == DEFAULT_REGISTRATION


def test_every_consumer_takes_the_one_default() -> None:
    assert TrackOptions().settings.registration == DEFAULT_REGISTRATION
    assert TrackerSettings().registration == DEFAULT_REGISTRATION
    assert PowellOptimizer().max_evaluations == BatchedPatternSearch().max_evaluations == 60
    assert tuple(OPTIMIZERS) == OPTIMIZER_NAMES == ("powell", "batched")


def test_optimizer_for_builds_the_named_optimizer_with_its_budget() -> None:
    opt = optimizer_for(RegistrationOptions(optimizer="batched", max_evaluations=90))
    assert isinstance(opt, BatchedPatternSearch) and opt.max_evaluations == 90


def test_zero_rolls_turn_reorientation_off_but_a_registrar_tries_one() -> None:
    off = RegistrationOptions(reorient_rolls=0)
    assert not off.reorients and off.registrar_rolls == 1
    assert DEFAULT_REGISTRATION.reorients and DEFAULT_REGISTRATION.registrar_rolls == 12


@pytest.mark.parametrize("text", ["ok", "semantic-only", "held:no-structure",
                                  "held:registration-unavailable", "held:frame-dropped"])
def test_a_status_reads_back_to_its_own_text(text: str) -> None:
    assert str(FrameStatus.parse(text)) == text


def test_status_constructors_give_the_wire_texts() -> None:
    assert (str(OK), str(SEMANTIC_ONLY)) == ("ok", "semantic-only")
    assert str(FrameStatus.stage_unavailable("perception")) == "held:perception-unavailable"
    assert str(FrameStatus.frame_error("FRAME_DROPPED")) == "held:frame-dropped"
    assert FrameStatus.parse("held:bad-frame").held and not FrameStatus.parse("ok").held
    assert FrameState.SEMANTIC_ONLY == "semantic-only"


def test_unknown_or_missing_statuses_are_not_held() -> None:
    assert [is_held(t) for t in (None, "", "ok", "okay:x", "held:x")] == [
        False, False, False, False, True]
    with pytest.raises(ValueError, match="unknown frame status"):
        FrameStatus.parse("ok:extra")
