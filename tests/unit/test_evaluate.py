"""evaluate / evaluate_folders / aggregate, the eval and report commands, HTML reports."""

from __future__ import annotations

import json
import math
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.cli import main
from breathvl.errors import InvalidCase, RenderingUnavailable
from breathvl.evaluation.report import write_case_report, write_report
from breathvl.geometry import Intrinsics, Pose
from breathvl.io.case import (
    Case,
    FrameEstimate,
    FrameLabel,
    LandmarkModel,
    Result,
    write_camera,
    write_jsonl,
    write_result,
)
from breathvl.io.tum import write_tum
from breathvl.metrics.evaluate import (
    METRIC_KEYS,
    aggregate_metrics,
    errors_by_tracking_state,
    evaluate,
    evaluate_folders,
    format_metrics_table,
    spread_calibration,
)

FPS = 10.0
K = Intrinsics(fx=100.0, fy=100.0, cx=50.0, cy=50.0, width=100, height=100)  # min side 100


def _pose(z: float, x: float = 0.0, yaw_deg: float = 0.0) -> Pose:
    return Pose(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(),
                np.array([x, 0.0, -z]))


def _lm(name: str, x: float, y: float) -> LandmarkModel:
    return LandmarkModel(name=name, x=x, y=y)


def _labels() -> list[FrameLabel]:
    return [
        FrameLabel(t=0.0, frame=0, has_gt=True, branch="Trachea", insertion_depth=0.2,
                   landmarks=[_lm("RMB", 40, 50), _lm("LMB", 60, 50)]),
        FrameLabel(t=0.1, frame=1, has_gt=True, branch="Trachea", insertion_depth=0.5,
                   landmarks=[_lm("RMB", 40, 50)]),
        FrameLabel(t=0.2, frame=2, has_gt=False, branch=None, insertion_depth=None,
                   landmarks=[_lm("RMB", 40, 50)], degradations=["bubbles", "blur"]),
        FrameLabel(t=0.3, frame=3, has_gt=True, branch="RMB", insertion_depth=0.1,
                   degradations=["blur"]),
    ]


def _case(path: Path) -> Case:
    poses = [_pose(0), _pose(10), _pose(20), _pose(30)]
    return Case(path, K, FPS, np.arange(4) / FPS, poses, _labels(), {})


def _estimates() -> tuple[list[Pose], list[FrameEstimate]]:
    poses = [_pose(0, x=3.0),                  # 3 mm
             _pose(10, x=4.0, yaw_deg=90.0),   # 4 mm, 90 deg
             _pose(20, x=500.0, yaw_deg=180),  # frame without GT: must not count
             _pose(30, x=12.0)]                # 12 mm
    frames = [
        FrameEstimate(t=0.0, frame=0, branch="Trachea", insertion_depth=0.3,
                      landmarks=[_lm("RMB", 45, 50), _lm("LMB", 90, 50)]),
        FrameEstimate(t=0.1, frame=1, branch="Trachea", insertion_depth=0.3,
                      landmarks=[_lm("RMB", 41, 50)]),
        FrameEstimate(t=0.2, frame=2, branch="LMB", insertion_depth=1.0,
                      landmarks=[_lm("LMB", 0, 0)]),
        FrameEstimate(t=0.3, frame=3, branch="Trachea", insertion_depth=0.9),
    ]
    return poses, frames


def _result(path: Path) -> Result:
    poses, frames = _estimates()
    return Result(path, np.arange(4) / FPS, poses, frames)


def test_evaluate_hand_worked_case_skips_frames_without_ground_truth(tmp_path):
    m = evaluate(_case(tmp_path), _result(tmp_path))
    assert set(METRIC_KEYS) <= set(m)
    assert m["frames_evaluated"] == 3 and m["frames_total"] == 4 and m["frames_missing"] == 0
    assert m["ate_trans_mm"] == pytest.approx((3 + 4 + 12) / 3)
    assert m["ate_rot_deg"] == pytest.approx(90 / 3)
    assert m["sr5"] == pytest.approx(2 / 3) and m["sr10"] == pytest.approx(2 / 3)
    # branches: gt T, T, RMB; pred T, T, T -> accuracy 2/3
    # Trachea: TP 2, FP 1 -> P 2/3, R 1, F1 0.8; RMB: FN 1 -> 0, 0, 0
    assert m["branch_acc"] == pytest.approx(2 / 3)
    assert m["branch_precision"] == pytest.approx(1 / 3)
    assert m["branch_recall"] == pytest.approx(1 / 2)
    assert m["branch_f1"] == pytest.approx(0.4)
    # depth on frames 0, 1 (right branch): errors 0.1 and -0.2
    assert m["depth_mae"] == pytest.approx(0.15)
    assert m["depth_rmse"] == pytest.approx(math.sqrt((0.01 + 0.04) / 2))
    # landmarks, hit radius 10 px at beta 0.1: frame 0 RMB d 5 hit, LMB d 30 miss;
    # frame 1 RMB d 1 hit; frame 3 none -> TP 2, FP 1, FN 1, F1 = 4/6.
    # beta 1 (100 px): all three hit -> F1 1
    assert m["lmk_counts_0.1"] == {"tp": 2, "fp": 1, "fn": 1}
    assert m["lmk_f1_0.1"] == pytest.approx(4 / 6)
    assert m["lmk_f1_1"] == pytest.approx(1.0)
    assert "LMB" not in m["branch_per_class"]  # only predicted on the frame without GT


def test_missing_poses_and_records_are_failures_not_errors(tmp_path):
    poses, frames = _estimates()
    result = Result(tmp_path, np.arange(2) / FPS, poses[:2], frames[:1])
    m = evaluate(_case(tmp_path), result)
    assert m["frames_missing"] == 1            # frame 3 (frame 2 has no GT)
    assert m["ate_trans_mm"] == pytest.approx(3.5)
    assert m["sr5"] == pytest.approx(2 / 3)    # the missing frame fails
    assert m["semantic_frames_missing"] == 2   # frames 1 and 3
    assert m["branch_acc"] == pytest.approx(1 / 3)


def test_no_right_branch_gives_null_depth_errors(tmp_path):
    poses, _ = _estimates()
    result = Result(tmp_path, np.arange(4) / FPS, poses, [])
    m = evaluate(_case(tmp_path), result)
    assert m["depth_mae"] is None and m["depth_rmse"] is None and m["depth_frames"] == 0
    assert m["branch_acc"] == 0.0


def test_result_with_too_many_poses_or_shifted_timestamps_is_invalid(tmp_path):
    poses, frames = _estimates()
    too_many = Result(tmp_path, np.arange(5) / FPS, [*poses, poses[0]], frames)
    with pytest.raises(InvalidCase, match="5 poses"):
        evaluate(_case(tmp_path), too_many)
    shifted = Result(tmp_path, np.arange(4) / FPS + 0.1, poses, frames)
    with pytest.raises(InvalidCase, match="timestamps"):
        evaluate(_case(tmp_path), shifted)
    outside = Result(tmp_path, np.arange(4) / FPS, poses,
                     [FrameEstimate(t=1.0, frame=10, branch="RMB")])
    with pytest.raises(InvalidCase, match="frame 10"):
        evaluate(_case(tmp_path), outside)


def test_aggregate_gives_mean_and_std_over_sequences_skipping_nulls():
    agg = aggregate_metrics([{"ate_trans_mm": 1.0, "depth_mae": None, "case": "a"},
                             {"ate_trans_mm": 3.0, "depth_mae": 0.2, "case": "b"}])
    assert agg["ate_trans_mm"] == {"mean": 2.0, "std": 1.0, "n": 2}  # population std
    assert agg["depth_mae"] == {"mean": 0.2, "std": 0.0, "n": 1}
    assert "case" not in agg
    assert aggregate_metrics([{"x": 1.0}, {"x": 3.0}], ddof=1)["x"]["std"] == pytest.approx(
        math.sqrt(2.0))


def test_table_shows_units_percent_and_missing_values(tmp_path):
    m = evaluate(_case(tmp_path), _result(tmp_path))
    m["depth_mae"] = None
    table = format_metrics_table(m)
    assert "6.333 mm" in table and "66.7 %" in table and "n/a" in table
    agg = format_metrics_table(aggregate_metrics([m, m]))
    assert "6.333 mm ± 0.000 mm" in agg


def _with_states(frames: list[FrameEstimate], states: list[str | None]) -> list[FrameEstimate]:
    return [f.model_copy(update={"tracking_state": s, "confidence": 0.5 if s else None,
                                 "position_spread_mm": 1.0 if s else None})
            for f, s in zip(frames, states, strict=True)]


def test_error_per_tracking_state_hand_worked(tmp_path):
    poses, frames = _estimates()
    # errors 3, 4, (no GT), 12 mm; frame 2 is lost but has no ground truth: left out
    frames = _with_states(frames, ["tracking", "uncertain", "lost", "tracking"])
    m = evaluate(_case(tmp_path), Result(tmp_path, np.arange(4) / FPS, poses, frames))
    # rotation errors 0, 90 (the uncertain frame: not more than 90), 0 degrees
    assert m["by_tracking_state"] == {
        "tracking": {"frames": 2, "fraction": pytest.approx(2 / 3),
                     "trans_mean_mm": pytest.approx(7.5), "trans_median_mm": pytest.approx(7.5),
                     "rot_median_deg": pytest.approx(0.0, abs=1e-6),
                     "rot_over_90_fraction": 0.0},
        "uncertain": {"frames": 1, "fraction": pytest.approx(1 / 3),
                      "trans_mean_mm": pytest.approx(4.0), "trans_median_mm": pytest.approx(4.0),
                      "rot_median_deg": pytest.approx(90.0), "rot_over_90_fraction": 0.0},
        "lost": {"frames": 0, "fraction": 0.0, "trans_mean_mm": None, "trans_median_mm": None,
                 "rot_median_deg": None, "rot_over_90_fraction": None},
    }
    # every spread is 1 mm and every error is 3 mm or more: covered on no frame
    assert m["calibration"]["frames"] == 3 and m["calibration"]["spread_coverage"] == 0.0
    rows = {ln.split("  ")[0]: ln.split("  ")[-1].strip()
            for ln in format_metrics_table(m).splitlines()}
    assert rows["state tracking"] == "66.7 % of frames, error mean 7.500 mm, median 7.500 mm"
    assert rows["state lost"] == "0.0 % of frames, error mean n/a, median n/a"


def test_error_per_state_leaves_out_frames_without_a_pose_or_a_state():
    errors = np.array([1.0, np.nan, 5.0, 2.0, 9.0, 4.0])
    states = ["tracking", "lost", "lost", None, "tracking", "tracking"]
    by_state = errors_by_tracking_state(states, errors)
    assert by_state is not None
    # 5 frames have a state; the lost frame without a pose counts but has no error
    assert by_state["lost"] == {"frames": 2, "fraction": 0.4, "trans_mean_mm": 5.0,
                                "trans_median_mm": 5.0}
    assert by_state["tracking"]["trans_mean_mm"] == pytest.approx(14 / 3)
    assert by_state["tracking"]["trans_median_mm"] == 4.0
    assert by_state["uncertain"]["frames"] == 0
    assert errors_by_tracking_state([None, None], errors[:2]) is None


def test_results_without_tracking_states_have_no_section(tmp_path):
    m = evaluate(_case(tmp_path), _result(tmp_path))
    assert "by_tracking_state" not in m and "calibration" not in m


def test_spread_calibration_hand_worked():
    errors = np.array([1.0, 2.0, 6.0, np.nan, 3.0, 20.0])
    rot = np.array([1.0, 5.0, 30.0, np.nan, 2.0, 170.0])
    spreads = [2.0, 2.0, 4.0, 1.0, None, 10.0]
    conf = [0.95, 1.0, 0.55, 0.9, 0.05, 0.0]
    cal = spread_calibration(spreads, conf, errors, rot)
    assert cal is not None
    # frames with a pose and a spread: 0, 1, 2, 5; within the spread: 0 and 1
    assert cal["frames"] == 4 and cal["spread_coverage"] == 0.5
    assert cal["spread_median_mm"] == 3.0
    bins = cal["by_confidence"]
    assert len(bins) == 10 and bins[0]["low"] == 0.0 and bins[9]["high"] == 1.0
    # 0.0 and 0.05 in the first decile; 0.95 and 1.0 (closed at the top) in the last
    assert bins[0] == {"low": 0.0, "high": 0.1, "frames": 2, "trans_median_mm": 11.5,
                       "rot_median_deg": 86.0}
    assert bins[9]["frames"] == 2 and bins[9]["trans_median_mm"] == 1.5
    assert bins[5]["frames"] == 1 and bins[5]["rot_median_deg"] == 30.0
    assert bins[3] == {"low": 0.3, "high": 0.4, "frames": 0, "trans_median_mm": None,
                       "rot_median_deg": None}
    assert spread_calibration([None, None], [None, None], errors[:2], rot[:2]) is None
    with pytest.raises(ValueError, match="one value per frame"):
        spread_calibration([1.0], [0.5, 0.5], errors[:2], rot[:2])


# ---- folders and the CLI (no mesh, no video needed) ------------------------------
def _write_case_folder(d: Path) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    case = _case(d)
    write_camera(d / "camera.json", K, FPS)
    write_tum(d / "poses_gt.tum", case.timestamps, case.poses_gt)
    write_jsonl(d / "labels.jsonl", case.labels)
    return d


def _write_result_folder(d: Path) -> Path:
    poses, frames = _estimates()
    write_result(d, np.arange(4) / FPS, poses, frames)
    return d


def test_evaluate_folders_writes_metrics_json_next_to_the_result(tmp_path):
    case_dir = _write_case_folder(tmp_path / "case")
    res_dir = _write_result_folder(tmp_path / "res")
    m = evaluate_folders(case_dir, res_dir)
    doc = json.loads((res_dir / "metrics.json").read_text())
    assert "by_tracking_state" not in doc
    assert doc["ate_trans_mm"] == pytest.approx((3 + 4 + 12) / 3, abs=1e-6)
    assert doc["sr5"] == pytest.approx(2 / 3)
    assert doc["frames_evaluated"] == 3
    assert m["lmk_f1_1"] == doc["lmk_f1_1"]


def test_metrics_json_has_the_error_per_state_of_frames_jsonl(tmp_path):
    case_dir = _write_case_folder(tmp_path / "case")
    poses, frames = _estimates()
    res_dir = tmp_path / "res"
    write_result(res_dir, np.arange(4) / FPS, poses,
                 _with_states(frames, ["lost", "lost", None, "tracking"]))
    evaluate_folders(case_dir, res_dir)
    doc = json.loads((res_dir / "metrics.json").read_text())["by_tracking_state"]
    assert doc["lost"]["frames"] == 2 and doc["lost"]["trans_mean_mm"] == pytest.approx(3.5)
    assert doc["tracking"]["trans_median_mm"] == pytest.approx(12.0, abs=1e-6)
    assert doc["uncertain"] == {"frames": 0, "fraction": 0.0, "trans_mean_mm": None,
                                "trans_median_mm": None, "rot_median_deg": None,
                                "rot_over_90_fraction": None}


def test_cli_eval_prints_the_table_and_writes_metrics(tmp_path, capsys):
    case_dir = _write_case_folder(tmp_path / "case")
    res_dir = _write_result_folder(tmp_path / "res")
    out = tmp_path / "out"
    rc = main(["eval", "--case", str(case_dir), "--result", str(res_dir), "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "ATE translation" in text and "6.333 mm" in text
    assert json.loads((out / "metrics.json").read_text())["frames_evaluated"] == 3


def test_cli_eval_with_report_degrades_without_map_and_video(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "breathvl.sim.render", None)  # renderer not importable
    case_dir = _write_case_folder(tmp_path / "case")
    res_dir = _write_result_folder(tmp_path / "res")
    rc = main(["eval", "--case", str(case_dir), "--result", str(res_dir), "--report"])
    assert rc == 0
    page = (res_dir / "report.html").read_text()
    assert "airway map not shown" in page and "video frames not shown" in page
    assert page.count("data:image/png;base64,") >= 3


def test_cli_eval_of_a_missing_case_exits_2(tmp_path, capsys):
    res_dir = _write_result_folder(tmp_path / "res")
    rc = main(["eval", "--case", str(tmp_path / "nope"), "--result", str(res_dir)])
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err


def test_cli_report_of_a_case_without_result(tmp_path):
    case_dir = _write_case_folder(tmp_path / "case")
    out = tmp_path / "page" / "case.html"
    assert main(["report", "--case", str(case_dir), "--out", str(out)]) == 0
    page = out.read_text()
    assert "ground truth only" in page and "Degradations" in page


# ---- reports with a map and a video ------------------------------------------------
def _write_map_and_video(d: Path, n_frames: int = 4) -> None:
    import cv2
    import trimesh

    from breathvl.airway.io import save_map
    from breathvl.airway.map import AirwayMap
    from breathvl.airway.tree import Branch, CenterlineTree

    tree = CenterlineTree([
        Branch("Trachea", None, ("RMB",), 0, np.array([[0, 0, 0], [0, 0, -40.0]]),
               np.array([8.0, 8.0])),
        Branch("RMB", "Trachea", (), 1, np.array([[0, 0, -40.0], [15, 0, -60.0]]),
               np.array([6.0, 6.0])),
    ])
    mesh = trimesh.creation.cylinder(radius=8.0, height=40.0)
    mesh.apply_translation([0, 0, -20.0])
    save_map(d, AirwayMap(mesh, tree))
    writer = cv2.VideoWriter(str(d / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS,
                             (K.width, K.height))
    for i in range(n_frames):
        writer.write(np.full((K.height, K.width, 3), 40 * i + 30, np.uint8))
    writer.release()


def test_case_report_with_map_and_video_has_no_degradation_notes(tmp_path):
    case_dir = _write_case_folder(tmp_path / "case")
    _write_map_and_video(case_dir)
    from breathvl.io.case import read_case

    page = write_case_report(read_case(case_dir), tmp_path / "r.html").read_text()
    assert 'class="note"' not in page
    assert page.count("data:image/png;base64,") == 4  # trajectory, branches, degradations, frames


def _fake_renderer_module(fail: bool) -> types.ModuleType:
    mod = types.ModuleType("breathvl.sim.render")
    calls: list[Pose] = []

    class BronchoscopeRenderer:
        def __init__(self, mesh, intrinsics):
            if fail:
                raise RenderingUnavailable("no EGL or OSMesa platform")
            self.intrinsics = intrinsics

        def render(self, pose):
            calls.append(pose)
            rgb = np.zeros((self.intrinsics.height, self.intrinsics.width, 3), np.uint8)
            return types.SimpleNamespace(rgb=rgb)

    mod.BronchoscopeRenderer = BronchoscopeRenderer  # type: ignore[attr-defined]
    mod.calls = calls  # type: ignore[attr-defined]
    return mod


@pytest.mark.parametrize("fail", [False, True])
def test_result_report_renders_virtual_views_or_says_why_not(tmp_path, monkeypatch, fail):
    mod = _fake_renderer_module(fail)
    monkeypatch.setitem(sys.modules, "breathvl.sim.render", mod)
    case_dir = _write_case_folder(tmp_path / "case")
    _write_map_and_video(case_dir)
    from breathvl.io.case import read_case

    case, result = read_case(case_dir), _result(tmp_path)
    page = write_report(case, result, evaluate(case, result), tmp_path / "r.html").read_text()
    assert "ATE translation" in page and "Error over time" in page
    if fail:
        assert "virtual views not shown: no EGL or OSMesa platform" in page
    else:
        assert 'class="note"' not in page
        assert len(mod.calls) == 4  # one render per sample frame (4 frames < 6)
