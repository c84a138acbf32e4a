"""Trajectory metrics for planning: ATE, RPE, final position error and final yaw error.

All positions are 2-D, in the dataset's spacing units (metres / metric_waypoint_spacing), expressed
in the frame of the robot at planning time, as NWM's planning evaluation uses them.

ATE and RPE reproduce what NWM computes with the `evo` package (`main_ape.ape` and `main_rpe.rpe`
with `PoseRelation.translation_part`, `align=False`, `correct_scale=False`, RPE over consecutive
frames `delta=1`): NWM builds both trajectories with one constant orientation for every pose, so
the rotation cancels and the errors depend on positions only:

    ATE = sqrt(mean_i ||p_i - p*_i||^2)                                  over the N poses
    RPE = sqrt(mean_i ||(p_{i+1} - p_i) - (p*_{i+1} - p*_i)||^2)         over the N-1 pairs

evo itself is GPL-3.0, so it is not a dependency; tests cross-check these formulas against evo
where it is installed. PosErr and YawErr are the paper's final-step errors (Eqs. pos_err, yaw_err).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Map angles (radians) to (-pi, pi] via atan2(sin, cos), as the paper's wrap()."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def _as_positions(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected positions of shape (N, 2), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: positions contain NaN or inf")
    return arr


def _check_pair(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    p = _as_positions(pred, "pred")
    q = _as_positions(gt, "gt")
    if p.shape != q.shape:
        raise ValueError(f"pred {p.shape} and gt {q.shape} must have the same number of poses")
    if len(p) == 0:
        raise ValueError("trajectories are empty")
    return p, q


def ate(pred, gt) -> float:
    """Absolute trajectory error: translation RMSE, no alignment. pred, gt: (N, 2)."""
    p, q = _check_pair(pred, gt)
    return float(np.sqrt(np.mean(np.sum((p - q) ** 2, axis=1))))


def rpe(pred, gt, delta: int = 1) -> float:
    """Relative pose error (translation RMSE) over pose pairs `delta` frames apart. pred, gt: (N, 2).

    Needs N > delta; with a single pose there is no relative motion and this raises ValueError.
    """
    p, q = _check_pair(pred, gt)
    if delta < 1 or len(p) <= delta:
        raise ValueError(f"rpe: need more than delta={delta} poses, got {len(p)}")
    dp = p[delta:] - p[:-delta]
    dq = q[delta:] - q[:-delta]
    return float(np.sqrt(np.mean(np.sum((dp - dq) ** 2, axis=1))))


def position_error(pred_final, gt_final) -> float:
    """PosErr = ||p_T - p*_T||_2 for final positions (2,)."""
    a = np.asarray(pred_final, dtype=np.float64).reshape(2)
    b = np.asarray(gt_final, dtype=np.float64).reshape(2)
    return float(np.linalg.norm(a - b))


def yaw_error(pred_yaw: float, gt_yaw: float) -> float:
    """YawErr = |wrap(psi_T - psi*_T)| in radians, in [0, pi]."""
    return float(abs(wrap_angle(float(pred_yaw) - float(gt_yaw))))


@dataclass(frozen=True)
class TrajectoryMetrics:
    """Per-sample trajectory metrics (spacing units, radians). `rpe` is NaN for one-pose paths."""

    ate: float
    rpe: float
    pos_err: float
    yaw_err: float

    def to_dict(self) -> dict[str, float | None]:
        # JSON has no NaN: an undefined metric is written as null.
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}


def trajectory_metrics(pred_pos, pred_yaw_final: float, gt_pos, gt_yaw_final: float) -> TrajectoryMetrics:
    """All four metrics for one planned trajectory against its ground truth.

    pred_pos, gt_pos: (N, 2) positions of the N future poses; *_yaw_final: yaw of the last pose
    (radians, relative to the start heading).
    """
    p, q = _check_pair(pred_pos, gt_pos)
    return TrajectoryMetrics(
        ate=ate(p, q),
        rpe=rpe(p, q) if len(p) > 1 else float("nan"),
        pos_err=position_error(p[-1], q[-1]),
        yaw_err=yaw_error(pred_yaw_final, gt_yaw_final),
    )
