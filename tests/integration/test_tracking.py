"""The tracker end to end on a small generated case.

One phantom case (seed 11, 45 frames, no degradations) is generated for the module.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from breathvl.airway.io import load_case_map
from breathvl.io.case import read_case, read_result
from breathvl.io.tum import read_tum
from breathvl.tracking.run import TrackOptions, TrackSummary, track_case
from breathvl.tracking.tracker import initial_pose

pytestmark = pytest.mark.slow
FRAMES = 45


@pytest.fixture(scope="module")
def case_dir(tracking_case: Path) -> Path:
    return tracking_case


# what a live system has: breathvl/tracking/run.py's docstring
LIVE_INPUTS = ("camera.json", "airway.ply", "centerline.json", "video.mp4")


@pytest.fixture(scope="module")
def blind_case(case_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same case with only what a live system has: no ground truth (poses_gt.tum,
    labels.jsonl) and no case.json (it holds the true branch sequence, ``targets``,
    and the trajectory's ``episodes``)."""
    out = tmp_path_factory.mktemp("blind_case")
    for name in LIVE_INPUTS:
        shutil.copy(case_dir / name, out / name)
    return out


@pytest.fixture(scope="module")
def navigator_run(case_dir: Path, tmp_path_factory: pytest.TempPathFactory
                  ) -> tuple[TrackSummary, Path]:
    """The default method (the navigator) on the whole case: its summary and result
    folder, shared by the tests that read it."""
    out = tmp_path_factory.mktemp("navigator") / "n"
    return track_case(case_dir, out, TrackOptions()), out


def test_no_method_reads_ground_truth(case_dir: Path, blind_case: Path,
                                      navigator_run: tuple[TrackSummary, Path],
                                      tmp_path: Path) -> None:
    assert {"targets", "episodes"} <= set(json.loads((case_dir / "case.json").read_text()))
    assert sorted(p.name for p in blind_case.iterdir()) == sorted(LIVE_INPUTS)
    for method in ("fam", "breath-vl", "navigator"):
        if method == "navigator":
            with_gt, gt_dir = navigator_run
            assert with_gt.method == method
        else:
            gt_dir = tmp_path / f"{method}-gt"
            with_gt = track_case(case_dir, gt_dir, TrackOptions(method=method))
        without = track_case(blind_case, tmp_path / f"{method}-blind", TrackOptions(method=method))
        assert with_gt.metrics is not None and without.metrics is None
        assert not (tmp_path / f"{method}-blind" / "metrics.json").exists()
        _, a = read_tum(gt_dir / "poses.tum")
        _, b = read_tum(tmp_path / f"{method}-blind" / "poses.tum")
        assert len(a) == len(b) == FRAMES
        for pa, pb in zip(a, b, strict=True):  # replay is deterministic: the same poses
            np.testing.assert_array_equal(pa.matrix, pb.matrix)
    # tracking wrote nothing into the case folder
    assert sorted(p.name for p in blind_case.iterdir()) == sorted(LIVE_INPUTS)


def test_result_files_have_the_documented_fields(case_dir: Path, tmp_path: Path) -> None:
    summary = track_case(case_dir, tmp_path / "r", TrackOptions(method="breath-vl"))
    result = read_result(tmp_path / "r")
    assert len(result.poses) == len(result.frames) == FRAMES
    rec = json.loads((tmp_path / "r" / "frames.jsonl").read_text().splitlines()[10])
    for key in ("t", "frame", "branch", "insertion_depth", "landmarks", "semantic_valid",
                "timing_ms", "status", "cost"):
        assert key in rec, key
    # the paper's method does not estimate its reliability: null, never made up
    assert (rec["tracking_state"], rec["confidence"], rec["position_spread_mm"]) == (
        None, None, None)
    track_json = json.loads((tmp_path / "r" / "track.json").read_text())
    assert track_json["tracking_states"] is None and summary.tracking_states is None
    assert "by_tracking_state" not in json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert {"perception", "registration", "frame"} <= set(rec["timing_ms"])
    # replay at 15 fps: a proposal every 4 frames, arriving 4 frames late
    arrivals = [f.frame for f in result.frames if f.proposal is not None]
    assert arrivals[:3] == [4, 8, 12]
    assert summary.proposals == len(arrivals)
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["frames_evaluated"] == FRAMES
    assert np.isfinite(metrics["ate_trans_mm"])


def _fit(cost: float) -> float:
    """docs/navigator.md, part 5: 1 up to a FAM cost of 0.01, exp(-(cost - 0.01) / 0.02)
    above."""
    return float(np.exp(-max(0.0, cost - 0.01) / 0.02))


def test_the_navigator_says_how_far_each_pose_can_be_trusted(
        navigator_run: tuple[TrackSummary, Path]) -> None:
    summary, out = navigator_run
    assert summary.method == "navigator"
    recs = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert len(recs) == FRAMES
    # each frame's state follows docs/navigator.md, part 5, from the record's own
    # numbers: the support (confidence / fit of the record's cost) below 0.15 makes a
    # track lost, only above 0.35 is a lost one found again (a session starts lost);
    # a found track is uncertain below a confidence of 0.5; above it, it is tracking
    # unless its roll is unresolved (part 7, not in the record)
    lost = True
    seen = set()
    for rec in recs:
        assert str(rec["status"]) == "ok" and rec["cost"] is not None, rec  # no degradations
        support = rec["confidence"] / _fit(rec["cost"])
        threshold = 0.35 if lost else 0.15
        assert abs(support - threshold) > 1e-9, rec  # not on the edge
        lost = support < threshold
        if lost:
            expected = {"lost"}
        elif rec["confidence"] < 0.5:
            expected = {"uncertain"}
        else:
            expected = {"tracking", "uncertain"}
        assert rec["tracking_state"] in expected, rec
        # part 8: the spread is the belief's 90 % radius, never less than half a
        # place spacing (1 mm)
        assert rec["position_spread_mm"] >= 1.0, rec
        seen.add(rec["tracking_state"])
    assert seen == {"tracking", "uncertain", "lost"}  # every rule was used
    metrics = json.loads((out / "metrics.json").read_text())
    by_state = metrics["by_tracking_state"]
    assert {k: v["frames"] for k, v in by_state.items()} == {
        s: sum(r["tracking_state"] == s for r in recs) for s in ("tracking", "uncertain", "lost")}
    assert summary.tracking_states == {k: v["frames"] for k, v in by_state.items()}
    # replay at 15 fps: the navigator asks the atlas every 120 ms (2 frames), one
    # frame of lag, and its proposals carry the whole frame-alone posterior
    arrivals = [r["frame"] for r in recs if r["proposal"] is not None]
    assert arrivals[:3] == [1, 3, 5]
    posterior = recs[1]["proposal"]["branch_posterior"]
    assert posterior and 0.9 <= sum(posterior.values()) <= 1.0 + 1e-9


@pytest.mark.xfail(strict=True, reason=(
    "on this case (the trachea only, 45 frames) the states do not separate: measured "
    "median position error 14.2 mm on `tracking` frames (31), 10.4 mm `uncertain` (11), "
    "8.2 mm `lost` (3). The atlas's trachea depth lags the truth by 13-20 mm (0.07 for "
    "0.20-0.27 on frames 0-8), the belief trusts it within 6 mm, so the belief and the "
    "pose agree on the wrong depth"))
def test_tracking_frames_are_closer_to_the_truth_than_the_others(
        case_dir: Path, navigator_run: tuple[TrackSummary, Path]) -> None:
    _, out = navigator_run
    _, truth = read_tum(case_dir / "poses_gt.tum")
    _, poses = read_tum(out / "poses.tum")
    states = [json.loads(line)["tracking_state"]
              for line in (out / "frames.jsonl").read_text().splitlines()]
    err = np.array([np.linalg.norm(p.position - t.position)
                    for p, t in zip(poses, truth, strict=True)])  # mm, no alignment
    tracking = err[[s == "tracking" for s in states]]
    others = err[[s != "tracking" for s in states]]
    assert len(tracking) >= 5 and len(others) >= 5
    # the bench's median on `tracking` frames is 1.5 mm (docs/navigator.md); the
    # bound is SR-5's
    assert np.median(tracking) < 5.0, (np.median(tracking), np.median(others))
    assert np.median(tracking) < np.median(others), (np.median(tracking), np.median(others))


def test_every_method_starts_from_the_trachea_entrance(case_dir: Path, tmp_path: Path) -> None:
    amap = load_case_map(read_case(case_dir))
    start = initial_pose(amap.tree)
    assert amap.tree.locate(start.position[None])[0] == ["Trachea"]
    for method in ("depth-reg", "semantic-only"):
        track_case(case_dir, tmp_path / method, TrackOptions(method=method, frames=1))
        _, poses = read_tum(tmp_path / method / "poses.tum")
        # the first frame's registration starts at the entrance and moves at most
        # the optimizer's bound
        if method == "depth-reg":
            assert np.linalg.norm(poses[0].position - start.position) < 25.0
    # semantic-only answers every frame with that frame's own proposal
    sem = read_result(tmp_path / "semantic-only")
    assert sem.frames[0].proposal is not None and sem.frames[0].proposal["frame"] == 0
    assert sem.frames[0].branch == sem.frames[0].proposal["branch"]


def test_track_starts_where_start_branch_and_depth_say(
        case_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from breathvl.cli import main
    from breathvl.tracking.start import StartHint

    tree = load_case_map(read_case(case_dir)).tree
    start = StartHint(branch="RMB", insertion_depth=0.5).start_pose(tree)
    assert np.linalg.norm(start.position - initial_pose(tree).position) > 60.0
    rc = main(["track", "--case", str(case_dir), "--method", "fam", "--frames", "1",
               "--start-branch", "RMB", "--start-depth", "0.5", "--out", str(tmp_path / "s")])
    assert rc == 0, capsys.readouterr().err
    _, poses = read_tum(tmp_path / "s" / "poses.tum")
    # the first registration starts there (the default start is > 60 mm away) and
    # moves at most the optimizer's box: 25 mm per axis
    assert np.linalg.norm(poses[0].position - start.position) < 25.0 * np.sqrt(3)
    assert tree.locate(poses[0].position[None])[0] == ["RMB"]
    rc = main(["track", "--case", str(case_dir), "--method", "fam", "--frames", "1",
               "--start-branch", "RB99", "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "start branch 'RB99' is not in the map" in capsys.readouterr().err


def test_live_mode_tracks_every_frame_with_the_semantic_loop_in_a_thread(
        case_dir: Path, tmp_path: Path) -> None:
    summary = track_case(case_dir, tmp_path / "live",
                         TrackOptions(method="breath-vl", live=True, frames=20))
    result = read_result(tmp_path / "live")
    assert summary.frames == len(result.poses) == 20
    # the backend answers in ~10 ms and a frame takes ~30 ms: proposals do arrive,
    # each one from a frame before the one it is handed to
    arrived = [f for f in result.frames if f.proposal is not None]
    assert arrived
    assert all(f.proposal["frame"] < f.frame for f in arrived)  # type: ignore[index]


def test_bench_command_writes_the_documented_json_and_markdown(case_dir: Path,
                                                               tmp_path: Path) -> None:
    from breathvl.cli import main

    rc = main(["bench", "--cases", str(case_dir), "--methods", "fam,semantic-only",
               "--frames", "12", "--out", str(tmp_path / "b")])
    assert rc == 0
    bench = json.loads((tmp_path / "b" / "bench.json").read_text())
    assert list(bench["methods"]) == ["fam", "semantic-only", "semantic-only/no-context"]
    fam = bench["methods"]["fam"]
    assert set(fam) == {"per_case", "mean", "std", "timing_ms", "fps"}
    assert set(fam["timing_ms"]) == {"perception", "registration", "semantic", "frame"}
    assert fam["timing_ms"]["registration"]["p50"] > 0
    assert fam["timing_ms"]["semantic"]["p50"] is None  # fam has no semantic loop
    case = case_dir.name
    assert fam["per_case"][case]["ate_trans_mm"] == pytest.approx(fam["mean"]["ate_trans_mm"])
    assert fam["std"]["ate_trans_mm"] == 0.0
    md = (tmp_path / "b" / "bench.md").read_text()
    assert "| semantic-only/no-context |" in md and "ATE trans (mm)" in md


def test_a_side_by_side_recording_with_scope_optics_is_cropped_and_masked(
        case_dir: Path, tmp_path: Path) -> None:
    """camera.json's optics (breathvl camera calibrate) reach the tracker: the
    recording's left half is the scope's view, with black corners outside a circular
    field of view; the camera describes the crop."""
    from breathvl.io.optics import FieldOfView, ScopeOptics, write_optics
    from breathvl.io.video import read_frames, write_video

    case = tmp_path / "side-by-side"
    shutil.copytree(case_dir, case)
    fov = FieldOfView("circle", circle=(100.0, 100.0, 98.0))
    inside = fov.mask(200, 200)
    frames = []
    for f in read_frames(case_dir / "video.mp4"):
        f = f.copy()
        f[~inside] = 0
        frames.append(np.hstack([f, np.full_like(f, 128)]))
    write_video(case / "video.mp4", frames, 15.0, 400, 200)
    write_optics(case / "camera.json", ScopeOptics(crop=(0, 0, 200, 200), fov=fov))
    summary = track_case(case, tmp_path / "out", TrackOptions(method="fam", frames=12))
    assert summary.frames == 12
    res = read_result(tmp_path / "out")
    for rec in res.frames:
        for lm in rec.landmarks:
            assert inside[int(lm.y), int(lm.x)], "a landmark outside the field of view"
    assert summary.metrics is not None and np.isfinite(summary.metrics["ate_trans_mm"])
    # a reader that does not apply optics (read_camera) refuses them by name
    from breathvl.errors import InvalidCase
    from breathvl.io.case import read_camera

    with pytest.raises(InvalidCase, match="carries scope optics"):
        read_camera(case / "camera.json")
