"""bench/sweep.py's settings: PATH=VALUE parsed, applied through the nested tracker
settings, and refused with a message that names the problem."""

from __future__ import annotations

import pytest

from breathvl.tracking.tracker import TrackerSettings
from tests.bench_scripts import bench_script


@pytest.fixture(scope="module")
def sweep():
    with bench_script("sweep") as module:
        yield module


def test_a_nested_setting_is_set_and_nothing_else(sweep):
    path, value = sweep.parse_override("navigator.belief.relocalize=1e-3")
    assert (path, value) == ("navigator.belief.relocalize", 1e-3)
    base = TrackerSettings()
    s = sweep.with_setting(base, path, value)
    assert s.navigator.belief.relocalize == 1e-3
    assert s.navigator.belief.proposal_power == base.navigator.belief.proposal_power
    assert s.navigator.max_evaluations == base.navigator.max_evaluations
    assert base.navigator.belief.relocalize == 1e-4  # the shipped settings are untouched


def test_an_int_is_taken_for_a_float_and_bools_stay_bools(sweep):
    s = sweep.with_setting(TrackerSettings(), "navigator.belief.proposal_power", 1)
    assert s.navigator.belief.proposal_power == 1.0
    assert isinstance(s.navigator.belief.proposal_power, float)
    s = sweep.with_setting(TrackerSettings(), "navigator.frame_motion", False)
    assert s.navigator.frame_motion is False
    with pytest.raises(ValueError, match="expected a bool"):
        sweep.with_setting(TrackerSettings(), "navigator.frame_motion", 0)
    with pytest.raises(ValueError, match="expected a float"):
        sweep.with_setting(TrackerSettings(), "navigator.belief.relocalize", "small")


@pytest.mark.parametrize("path, message", [
    ("navigator.belief.relocalise", "no setting 'relocalise'"),
    ("navigator.belief", "a group of settings"),
    ("navigator.max_evaluations.x", "is a value, not a group"),
])
def test_a_path_that_names_no_setting_is_refused(sweep, path, message):
    with pytest.raises(ValueError, match=message):
        sweep.with_setting(TrackerSettings(), path, 1)


@pytest.mark.parametrize("text, message", [
    ("navigator.belief.relocalize", "PATH=VALUE"),
    ("navigator.belief.relocalize=1e-4x", "must be JSON"),
    ("Navigator=1", "PATH=VALUE"),
])
def test_a_malformed_setting_is_refused(sweep, text, message):
    with pytest.raises(ValueError, match=message):
        sweep.parse_override(text)


def test_the_options_are_the_bench_s(sweep):
    opts = sweep.sweep_options("navigator", [("navigator.belief.proposal_power", 0.5)])
    assert opts.method == "navigator"
    assert opts.settings.registration.optimizer == "powell"  # bench/tracking.py's
    assert opts.settings.navigator.belief.proposal_power == 0.5


def test_the_summary_line_is_the_mean_over_the_cases_that_have_each_metric(sweep):
    per_case = {
        "a": {"ate_trans_mm": 2.0, "ate_rot_deg": 10.0, "sr10": 0.9, "branch_acc": None},
        "b": {"ate_trans_mm": 4.0, "ate_rot_deg": 20.0, "sr10": 0.7, "branch_acc": 0.8},
    }
    line = sweep.summary_line("navigator tuning x", per_case)
    assert line == ("navigator tuning x: ATE 3.00 mm, rot 15.0 deg, SR-10 80.0 %, "
                    "branch 0.800 | a:2.00 b:4.00")


def test_the_start_is_split_from_the_rest_and_missing_frames_are_left_out(sweep):
    errors = [10.0, float("nan"), 20.0, 1.0, 3.0]
    assert sweep.start_split(errors, 3) == {"ate_start_mm": 15.0, "ate_after_start_mm": 2.0}
    assert sweep.start_split(errors, 10) == {"ate_start_mm": 8.5, "ate_after_start_mm": None}
    assert sweep.start_split([float("nan")], 1) == {"ate_start_mm": None,
                                                     "ate_after_start_mm": None}


def test_the_summary_line_shows_the_start_split_when_the_cases_have_it(sweep):
    per_case = {
        "a": {"ate_trans_mm": 2.0, "ate_rot_deg": 10.0, "sr10": 0.9, "branch_acc": 0.8,
              "ate_start_mm": 9.0, "ate_after_start_mm": 1.0},
        "b": {"ate_trans_mm": 4.0, "ate_rot_deg": 20.0, "sr10": 0.7, "branch_acc": 0.8,
              "ate_start_mm": 5.0, "ate_after_start_mm": 3.0},
    }
    line = sweep.summary_line("navigator tuning x", per_case)
    assert line == ("navigator tuning x: ATE 3.00 mm, rot 15.0 deg, SR-10 80.0 %, "
                    "branch 0.800, start 7.00 / after it 2.00 mm | a:2.00 b:4.00")


def test_the_states_are_counted_from_the_metrics_and_pooled_over_the_cases(sweep):
    metrics = {"by_tracking_state": {"tracking": {"frames": 200, "rot_over_90_fraction": 0.05}},
               "calibration": {"frames": 300, "spread_coverage": 0.9}}
    assert sweep.state_counts(metrics) == {"tracking_frames": 200, "tracking_over_90_frames": 10,
                                           "spread_frames": 300, "spread_covered_frames": 270}
    assert sweep.state_counts({}) == dict.fromkeys(sweep.STATE_KEYS, 0)
    per_case = {
        "a": {"ate_trans_mm": 2.0, "ate_rot_deg": 10.0, "sr10": 0.9, "branch_acc": 0.8,
              **sweep.state_counts(metrics)},
        "b": {"ate_trans_mm": 4.0, "ate_rot_deg": 20.0, "sr10": 0.7, "branch_acc": 0.8,
              "tracking_frames": 100, "tracking_over_90_frames": 20, "spread_frames": 100,
              "spread_covered_frames": 50},
    }
    line = sweep.summary_line("navigator tuning x", per_case)
    assert line == ("navigator tuning x: ATE 3.00 mm, rot 15.0 deg, SR-10 80.0 %, "
                    "branch 0.800, tracking > 90 deg off 10.0 %, spread covers 80.0 % "
                    "| a:2.00 b:4.00")
