"""Trajectory metrics of SPEC.md: ATE_trans, ATE_rot, SR-5, SR-10.

No alignment and no scale fitting: the airway map fixes the frame and the scale, so
estimated and ground-truth poses are compared as they are, frame by frame.

Missing estimates: a ground-truth frame without an estimate (``None`` in the list of
estimates) is left out of the ATE means (there is no error to average) but counts as
a failure in SR-5 / SR-10 (the tracker did not localize the frame). Per-frame error
arrays hold NaN there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl.geometry import Pose

FloatArray = NDArray[np.float64]

SR_THRESHOLDS_MM = (5.0, 10.0)


def translation_errors_mm(gt_positions: FloatArray, est_positions: FloatArray) -> FloatArray:
    """Per-frame translation error ||T_est - T_gt||.

    Args:
        gt_positions: (N, 3) float64, mm, CT frame, ground-truth camera centres.
        est_positions: (N, 3) float64, mm, CT frame, estimated camera centres.
    Returns:
        (N,) float64, mm.
    """
    gt = np.asarray(gt_positions, dtype=np.float64).reshape(-1, 3)
    est = np.asarray(est_positions, dtype=np.float64).reshape(-1, 3)
    if gt.shape != est.shape:
        raise ValueError(f"{len(gt)} ground-truth positions for {len(est)} estimates")
    return np.linalg.norm(est - gt, axis=1)


def rotation_errors_deg(gt_rotations: FloatArray, est_rotations: FloatArray) -> FloatArray:
    """Per-frame rotation error arccos((tr(R_gt^-1 R_est) - 1) / 2), in degrees.

    Computed as ``atan2(|vee(R - R^T)| / 2, (tr(R) - 1) / 2)`` with ``R = R_gt^T R_est``,
    which equals the clipped arccos for rotation matrices but keeps full precision
    near 0 and 180 degrees (where arccos of a rounded cosine loses about 1e-6 degrees).

    Args:
        gt_rotations: (N, 3, 3) float64, camera-to-world rotations (ground truth).
        est_rotations: (N, 3, 3) float64, camera-to-world rotations (estimated).
    Returns:
        (N,) float64, degrees in [0, 180].
    """
    gt = np.asarray(gt_rotations, dtype=np.float64).reshape(-1, 3, 3)
    est = np.asarray(est_rotations, dtype=np.float64).reshape(-1, 3, 3)
    if gt.shape != est.shape:
        raise ValueError(f"{len(gt)} ground-truth rotations for {len(est)} estimates")
    rel = np.einsum("nji,njk->nik", gt, est)  # R_gt^T R_est
    cos = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    skew = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                     rel[:, 1, 0] - rel[:, 0, 1]], axis=1)
    sin = np.linalg.norm(skew, axis=1) / 2.0
    return np.degrees(np.arctan2(sin, np.clip(cos, -1.0, 1.0)))


def success_rate(trans_errors_mm: FloatArray, threshold_mm: float) -> float:
    """Fraction in [0, 1] of frames whose translation error is <= ``threshold_mm``.

    Args:
        trans_errors_mm: (N,) float64, mm; NaN marks a frame without an estimate,
            which counts as a failure.
    Returns:
        The fraction; NaN when N = 0.
    """
    e = np.asarray(trans_errors_mm, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        return float("nan")
    ok = np.where(np.isnan(e), False, e <= threshold_mm)
    return float(np.count_nonzero(ok) / len(e))


@dataclass(frozen=True)
class TrajectoryMetrics:
    """Trajectory metrics of one sequence.

    Attributes:
        ate_trans_mm: mean translation error over frames with an estimate, mm
            (NaN when there is none).
        ate_rot_deg: mean rotation error over frames with an estimate, degrees.
        sr5, sr10: fractions in [0, 1] of all evaluated frames with translation error
            <= 5 mm / <= 10 mm; frames without an estimate count as failures.
        frames_evaluated: number of frames compared (ground truth present).
        frames_missing: how many of them have no estimate.
        trans_errors_mm: (frames_evaluated,) float64, mm, NaN where missing.
        rot_errors_deg: (frames_evaluated,) float64, degrees, NaN where missing.
    """

    ate_trans_mm: float
    ate_rot_deg: float
    sr5: float
    sr10: float
    frames_evaluated: int
    frames_missing: int
    trans_errors_mm: FloatArray
    rot_errors_deg: FloatArray


def trajectory_metrics(gt_poses: Sequence[Pose],
                       est_poses: Sequence[Pose | None]) -> TrajectoryMetrics:
    """ATE_trans, ATE_rot, SR-5 and SR-10 of matched pose pairs.

    The caller has already matched the frames (same index = same frame) and dropped
    frames without ground truth.

    Args:
        gt_poses: N ground-truth camera-to-world poses (mm, CT frame).
        est_poses: N estimates, ``None`` where the tracker gave no pose.
    """
    if len(gt_poses) != len(est_poses):
        raise ValueError(f"{len(gt_poses)} ground-truth poses for {len(est_poses)} estimates")
    n = len(gt_poses)
    have = np.array([p is not None for p in est_poses], dtype=bool)
    trans = np.full(n, np.nan)
    rot = np.full(n, np.nan)
    idx = np.flatnonzero(have)
    have_list = [int(i) for i in idx]
    if len(idx):
        est = [p for p in est_poses if p is not None]
        gt = [gt_poses[i] for i in have_list]
        trans[idx] = translation_errors_mm(np.stack([p.position for p in gt]),
                                           np.stack([p.position for p in est]))
        rot[idx] = rotation_errors_deg(np.stack([p.rotation for p in gt]),
                                       np.stack([p.rotation for p in est]))
    mean_t = float(np.mean(trans[idx])) if len(idx) else float("nan")
    mean_r = float(np.mean(rot[idx])) if len(idx) else float("nan")
    return TrajectoryMetrics(
        ate_trans_mm=mean_t, ate_rot_deg=mean_r,
        sr5=success_rate(trans, SR_THRESHOLDS_MM[0]),
        sr10=success_rate(trans, SR_THRESHOLDS_MM[1]),
        frames_evaluated=n, frames_missing=int(n - len(idx)),
        trans_errors_mm=trans, rot_errors_deg=rot)
