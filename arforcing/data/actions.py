"""Pose -> action conditioning, exactly as NWM computes it, plus the per-step rollout convention.

An action is `[x, y, yaw]`: the target pose expressed in the *current* frame (translate by the
current position, rotate by -yaw_curr), x/y divided by the dataset's `metric_waypoint_spacing`
and min-max mapped to [-1, 1] with `action_min/action_max` (default (-2.5, -4) / (5, 4)); the yaw
difference is wrapped to [-pi, pi) and *not* normalised. Nothing is clipped (a 64-frame offset gives
values far outside [-1, 1]). The relative time of a target is `offset / 128`.

Array functions take numpy arrays and return float64 numpy arrays (the arithmetic follows NWM's
order of operations so results agree to the last bit or so). The planning functions are torch.

Conventions for feeding a model one step at a time (the rollout engine):
- `step_actions` (default): action of step k = pose of frame k in frame k-1's coordinates,
  normalised like training -- the same meaning as a training `y` with offset = stride.
- `nwm_rollout_compat_actions`: what NWM's public rollout evaluation feeds (see its docstring).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from arforcing.data.registry import ACTION_MAX, ACTION_MIN, DatasetSpec

REL_T_SCALE = 128.0  # NWM: rel_t = frame offset / 128 (a fixed constant in its datasets)


def _stats(spacing: float | DatasetSpec, spec: DatasetSpec | None) -> tuple[float, np.ndarray, np.ndarray]:
    """(spacing, action_min (1,2), action_max (1,2)); `spacing` may itself be a DatasetSpec."""
    if isinstance(spacing, DatasetSpec):
        spec = spec or spacing
        spacing = spacing.metric_waypoint_spacing
    lo, hi = (spec.action_min, spec.action_max) if spec is not None else (ACTION_MIN, ACTION_MAX)
    return float(spacing), np.asarray([lo], dtype=np.float64), np.asarray([hi], dtype=np.float64)


def wrap_angle_difference(theta1: np.ndarray | float, theta2: np.ndarray | float) -> np.ndarray:
    """theta2 - theta1 wrapped to [-pi, pi) (NWM's `angle_difference`)."""
    delta = np.asarray(theta2, dtype=np.float64) - theta1
    return delta - 2 * np.pi * np.floor((delta + np.pi) / (2 * np.pi))


def to_local(points: np.ndarray, origin: np.ndarray, origin_yaw: float) -> np.ndarray:
    """Points (N, 2) in world coordinates -> coordinates of the frame at `origin` with heading `origin_yaw`."""
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    rot = np.array([[c, -s], [s, c]])
    # (p - o) @ R == R^T (p - o): rotation by -yaw, written as NWM writes it (same rounding).
    return (np.asarray(points, dtype=np.float64) - origin).dot(rot)


def relative_poses(
    position: np.ndarray,
    yaw: np.ndarray,
    curr_index: int,
    target_indices: Sequence[int] | np.ndarray,
    spacing: float | DatasetSpec,
) -> np.ndarray:
    """Poses of `target_indices` in frame `curr_index`: (N, 3) = [x/spacing, y/spacing, wrapped dyaw].

    position (T, 2), yaw (T,). This is NWM's `goal_pos` before the min-max map.
    """
    spacing, _, _ = _stats(spacing, None)
    position = np.asarray(position, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(len(position))
    idx = np.asarray(target_indices, dtype=np.int64).reshape(-1)
    n = len(position)
    if not 0 <= curr_index < n or (idx.size and (idx.min() < 0 or idx.max() >= n)):
        raise IndexError(f"curr_index {curr_index} / target indices {idx.tolist()} outside the trajectory 0..{n - 1}")
    xy = to_local(position[idx], position[curr_index], yaw[curr_index]) / spacing
    dyaw = wrap_angle_difference(yaw[curr_index], yaw[idx])
    return np.concatenate([xy, dyaw.reshape(-1, 1)], axis=-1)


def normalize_xy(xy: np.ndarray, action_min: Sequence[float] = ACTION_MIN, action_max: Sequence[float] = ACTION_MAX) -> np.ndarray:
    """Min-max map (..., 2) spacing-unit xy to [-1, 1] (values outside the bounds stay outside)."""
    lo = np.asarray(action_min, dtype=np.float64)
    hi = np.asarray(action_max, dtype=np.float64)
    return (np.asarray(xy, dtype=np.float64) - lo) / (hi - lo) * 2 - 1


def unnormalize_xy(nxy, action_min: Sequence[float] = ACTION_MIN, action_max: Sequence[float] = ACTION_MAX):
    """Inverse of `normalize_xy`; works on numpy arrays and torch tensors (keeps dtype/device)."""
    if isinstance(nxy, torch.Tensor):
        lo = torch.as_tensor(action_min).to(nxy)
        hi = torch.as_tensor(action_max).to(nxy)
    else:
        nxy = np.asarray(nxy, dtype=np.float64)
        lo, hi = np.asarray(action_min, dtype=np.float64), np.asarray(action_max, dtype=np.float64)
    return (nxy + 1) / 2 * (hi - lo) + lo


def _normalize_actions(poses: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    out = poses.copy()
    out[:, :2] = normalize_xy(poses[:, :2], lo[0], hi[0])
    return out


def relative_time(offsets: Sequence[int] | np.ndarray | int) -> np.ndarray:
    """rel_t = frame offset / 128 (negative for past frames), float64."""
    return np.asarray(offsets, dtype=np.float64) / REL_T_SCALE


def training_targets(
    position: np.ndarray,
    yaw: np.ndarray,
    curr_index: int,
    target_indices: Sequence[int] | np.ndarray,
    spacing: float | DatasetSpec,
    spec: DatasetSpec | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """NWM's training conditioning for targets at `target_indices`: `y (N, 3)`, `rel_t (N,)`.

    Also the "time" evaluation action (a single jump of 4k frames) and, for offsets 1..H, NWM's
    `actions_cumulative_minmax`. `spec` (or `spacing` given as a DatasetSpec) sets action_min/max.
    """
    spacing_f, lo, hi = _stats(spacing, spec)
    poses = relative_poses(position, yaw, curr_index, target_indices, spacing_f)
    offsets = np.asarray(target_indices, dtype=np.int64).reshape(-1) - curr_index
    return _normalize_actions(poses, lo, hi), relative_time(offsets)


def step_actions(
    position: np.ndarray,
    yaw: np.ndarray,
    spacing: float | DatasetSpec,
    spec: DatasetSpec | None = None,
    *,
    stride: int = 1,
) -> np.ndarray:
    """Per-step actions for an autoregressive rollout over frames 0, stride, 2*stride, ... : (N-1, 3).

    Action k = pose of frame k*stride in the coordinates of frame (k-1)*stride, normalised like a
    training target with offset `stride` (pair it with rel_t = stride/128). This is the meaning
    the model learned, so it is the default for rollouts: for the AR window after context frame
    `c`, pass `position[c : c + L*stride + 1]`.
    """
    spacing_f, lo, hi = _stats(spacing, spec)
    position = np.asarray(position, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(len(position))
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    pos, yw = position[::stride], yaw[::stride]
    if len(pos) < 2:
        raise ValueError(f"step_actions needs at least 2 frames at stride {stride}; got {len(position)} poses")
    # vectorised form of relative_poses(k, [k+1]) for every k (same operations per row)
    d = pos[1:] - pos[:-1]
    c, s = np.cos(yw[:-1]), np.sin(yw[:-1])
    xy = np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c], axis=-1) / spacing_f
    dyaw = wrap_angle_difference(yw[:-1], yw[1:])
    return _normalize_actions(np.concatenate([xy, dyaw[:, None]], axis=-1), lo, hi)


def nwm_eval_deltas(
    position: np.ndarray,
    yaw: np.ndarray,
    curr_index: int,
    horizon: int,
    spacing: float | DatasetSpec,
    spec: DatasetSpec | None = None,
) -> np.ndarray:
    """What NWM's EvalDataset returns as actions: (horizon, 3) first differences of the normalised
    cumulative poses of frames curr+1..curr+horizon (first row kept as is)."""
    cumulative, _ = training_targets(position, yaw, curr_index, np.arange(curr_index + 1, curr_index + horizon + 1), spacing, spec)
    return np.concatenate([cumulative[:1], cumulative[1:] - cumulative[:-1]], axis=0)


def nwm_rollout_compat_actions(
    position: np.ndarray,
    yaw: np.ndarray,
    curr_index: int,
    n_steps: int,
    stride: int,
    spacing: float | DatasetSpec,
    spec: DatasetSpec | None = None,
) -> np.ndarray:
    """COMPATIBILITY OPTION, not the default: the actions NWM's public rollout evaluation feeds.

    Returns (n_steps, 3): sums over chunks of `stride` rows of `nwm_eval_deltas(...)` for the
    n_steps*stride frames after `curr_index` (pair with rel_t = stride/128).

    Why it differs from `step_actions`: the deltas are differences of *normalised cumulative*
    poses, all expressed in the start frame. Step 1 equals the training meaning, but for k > 1 the
    action is 2*(a_k - a_{k-1})/(max - min): the -1/3 offset of the min-max map in x cancels and
    the displacement is never rotated into the newest frame, while the model was trained on the
    pose of the target in the *current* frame. The yaw channel is the difference of yaws relative
    to the start frame, which does equal the per-step yaw change (mod 2pi). Use it only to
    reproduce NWM's published rollout numbers.
    """
    if stride < 1 or n_steps < 1:
        raise ValueError(f"n_steps and stride must be >= 1, got {n_steps}, {stride}")
    delta = nwm_eval_deltas(position, yaw, curr_index, n_steps * stride, spacing, spec)
    return delta.reshape(n_steps, stride, 3).sum(axis=1)


# --------------------------------------------------------------------------- planning (torch)
def nwm_plan_deltas(
    sample: torch.Tensor, horizon: int = 8, spec: DatasetSpec | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """NWM's planning parameterisation of a 3-D CEM sample `[dx, dy, s]` (B, 3).

    Returns `deltas (B, horizon, 3)`, `pred_positions (B, horizon, 2)` and `yaw_sum (B,)`:
    - deltas[..., :2]: the same normalised per-step displacement (dx, dy) at every step;
    - deltas[..., 2]: heading of the step, i.e. per-step difference of atan2(y, x) of the
      unnormalised displacements (so atan2(dy_u, dx_u) on step 1 and 0 after), plus `s * pi`
      on the last step;
    - pred_positions: cumulative sum of the unnormalised displacements (spacing units, start frame);
    - yaw_sum: the total yaw change (sum of deltas[..., 2]).
    NWM's planner multiplies the last-step yaw by pi a second time in its *final* rollout (after
    CEM); that is a bug there. Here the same function, with pi applied once, serves both the
    candidates and the final rollout.
    """
    if sample.ndim != 2 or sample.shape[1] != 3:
        raise ValueError(f"plan sample has shape {tuple(sample.shape)}, expected (B, 3)")
    lo, hi = (spec.action_min, spec.action_max) if spec is not None else (ACTION_MIN, ACTION_MAX)
    ndeltas = sample[:, None, :2].expand(-1, horizon, -1)
    deltas_u = unnormalize_xy(ndeltas, lo, hi)
    heading = torch.atan2(deltas_u[..., 1], deltas_u[..., 0])
    dyaw = torch.diff(heading, dim=1, prepend=torch.zeros_like(heading[:, :1]))
    dyaw = torch.cat([dyaw[:, :-1], (dyaw[:, -1] + sample[:, 2] * torch.pi)[:, None]], dim=1)
    deltas = torch.cat([ndeltas, dyaw[..., None]], dim=-1)
    return deltas, torch.cumsum(deltas_u, dim=1), dyaw.sum(dim=1)
