"""ATE_trans, ATE_rot, SR-5/SR-10: hand-worked cases and a cross-check against evo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from breathvl.geometry import Pose
from breathvl.io.tum import read_tum, write_tum
from breathvl.metrics.trajectory_metrics import (
    rotation_errors_deg,
    success_rate,
    trajectory_metrics,
    translation_errors_mm,
)


def _at(x: float, y: float, z: float, rot: np.ndarray | None = None) -> Pose:
    return Pose(np.eye(3) if rot is None else rot, np.array([x, y, z]))


def test_ate_and_sr_of_offsets_3_4_12_mm():
    gt = [_at(10, 20, 30), _at(11, 20, 30), _at(12, 20, 30)]
    # offsets 3 mm along x, 4 mm along y, 12 mm along z
    est = [_at(13, 20, 30), _at(11, 24, 30), _at(12, 20, 42)]
    m = trajectory_metrics(gt, est)
    assert m.ate_trans_mm == pytest.approx((3 + 4 + 12) / 3)  # 6.333...
    assert m.ate_rot_deg == pytest.approx(0.0, abs=1e-12)
    assert m.sr5 == pytest.approx(2 / 3)
    assert m.sr10 == pytest.approx(2 / 3)
    np.testing.assert_allclose(m.trans_errors_mm, [3, 4, 12])
    assert m.frames_evaluated == 3 and m.frames_missing == 0


def test_success_rate_counts_errors_at_the_threshold_as_success():
    e = np.array([5.0, 10.0, 10.000001, 4.999])
    assert success_rate(e, 5.0) == pytest.approx(2 / 4)
    assert success_rate(e, 10.0) == pytest.approx(3 / 4)


def test_success_rate_counts_missing_frames_as_failures_and_is_nan_when_empty():
    assert success_rate(np.array([1.0, np.nan]), 5.0) == pytest.approx(0.5)
    assert np.isnan(success_rate(np.array([]), 5.0))


def test_rotation_error_of_90_degrees_about_z_is_90():
    rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    m = trajectory_metrics([_at(0, 0, 0)], [_at(0, 0, 0, rz)])
    assert m.ate_rot_deg == pytest.approx(90.0, abs=1e-10)
    assert m.ate_trans_mm == 0.0


def test_rotation_error_is_relative_to_the_ground_truth_rotation():
    # both rotated by the same 40 deg about x, the estimate 30 deg more about its own y
    r_gt = Rotation.from_euler("x", 40, degrees=True)
    r_est = r_gt * Rotation.from_euler("y", 30, degrees=True)
    err = rotation_errors_deg(r_gt.as_matrix()[None], r_est.as_matrix()[None])
    assert err[0] == pytest.approx(30.0, abs=1e-10)


def test_rotation_error_is_precise_near_zero_and_180_degrees():
    tiny = Rotation.from_rotvec([0, 0, 1e-7]).as_matrix()
    flip = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    err = rotation_errors_deg(np.stack([np.eye(3)] * 2), np.stack([tiny, flip]))
    assert err[0] == pytest.approx(np.degrees(1e-7), rel=1e-6)
    assert err[1] == pytest.approx(180.0, abs=1e-9)


def test_missing_estimates_are_left_out_of_ate_and_fail_sr():
    gt = [_at(0, 0, 0), _at(1, 0, 0), _at(2, 0, 0), _at(3, 0, 0)]
    est = [_at(0, 2, 0), _at(1, 0, 6), None, None]  # errors 2 and 6 mm, two missing
    m = trajectory_metrics(gt, est)
    assert m.ate_trans_mm == pytest.approx(4.0)
    assert m.sr5 == pytest.approx(1 / 4)
    assert m.sr10 == pytest.approx(2 / 4)
    assert m.frames_missing == 2 and m.frames_evaluated == 4
    assert np.isnan(m.trans_errors_mm[2:]).all() and np.isnan(m.rot_errors_deg[3])


def test_no_estimate_at_all_gives_nan_ate_and_zero_sr():
    m = trajectory_metrics([_at(0, 0, 0)], [None])
    assert np.isnan(m.ate_trans_mm) and np.isnan(m.ate_rot_deg)
    assert m.sr5 == 0.0 and m.sr10 == 0.0


def test_translation_errors_reject_mismatched_lengths():
    with pytest.raises(ValueError):
        translation_errors_mm(np.zeros((2, 3)), np.zeros((3, 3)))


def _random_trajectories(n: int, seed: int) -> tuple[list[Pose], list[Pose]]:
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, 1.5, (n, 3)), axis=0) + [100.0, -50.0, 200.0]
    rots = Rotation.random(n, random_state=seed)
    gt = [Pose(rots[i].as_matrix(), pos[i]) for i in range(n)]
    d_rot = Rotation.from_rotvec(rng.normal(0, np.radians(4), (n, 3)))
    est = [Pose((rots[i] * d_rot[i]).as_matrix(), pos[i] + rng.normal(0, 3, 3))
           for i in range(n)]
    return gt, est


def test_metrics_agree_with_evo_ape_without_alignment(tmp_path):
    from evo.core import metrics as evo_metrics
    from evo.core.metrics import PoseRelation
    from evo.tools.file_interface import read_tum_trajectory_file

    gt, est = _random_trajectories(200, seed=7)
    t = np.arange(200) / 30.0
    write_tum(tmp_path / "gt.tum", t, gt)
    write_tum(tmp_path / "est.tum", t, est)
    # both tools read the same files, so rounding in the files does not matter
    _, gt_r = read_tum(tmp_path / "gt.tum")
    _, est_r = read_tum(tmp_path / "est.tum")
    ours = trajectory_metrics(gt_r, est_r)

    traj_ref = read_tum_trajectory_file(str(tmp_path / "gt.tum"))
    traj_est = read_tum_trajectory_file(str(tmp_path / "est.tum"))
    ape_t = evo_metrics.APE(PoseRelation.translation_part)
    ape_t.process_data((traj_ref, traj_est))
    ape_r = evo_metrics.APE(PoseRelation.rotation_angle_deg)
    ape_r.process_data((traj_ref, traj_est))

    np.testing.assert_allclose(ours.trans_errors_mm, ape_t.error, atol=1e-6, rtol=0)
    np.testing.assert_allclose(ours.rot_errors_deg, ape_r.error, atol=1e-6, rtol=0)
    assert ours.ate_trans_mm == pytest.approx(ape_t.get_statistic(evo_metrics.StatisticsType.mean),
                                              abs=1e-6)
    assert ours.ate_rot_deg == pytest.approx(ape_r.get_statistic(evo_metrics.StatisticsType.mean),
                                             abs=1e-6)
    # errors of a few mm: the SR values are neither 0 nor 1, so the check means something
    assert 0.0 < ours.sr5 < 1.0
    assert ours.sr5 == pytest.approx(float(np.mean(ape_t.error <= 5.0)))
    assert ours.sr10 == pytest.approx(float(np.mean(ape_t.error <= 10.0)))
