"""What the visual evaluation scores: horizons, observations from the eval index, and batches.

NWM's evaluation (its `EvalDataset` and inference script), which this reproduces:
- an index entry `(traj, curr_time, min_goal, max_goal)` is one observation: context frames
  `curr_time-K+1 .. curr_time` (stride 1), ground truth `curr_time+1 ..`; the goal range is unused;
- "time" mode: one direct prediction per horizon s, target frame `curr + fps*s`, action = the
  target pose in the current frame (training meaning), rel_t = fps*s / 128;
- "rollout" mode at R fps: stride = fps/R frames per step, `max(s)*R` autoregressive steps, action
  per step, rel_t = stride/128; horizon s is scored on step `s*R` (frame `curr + fps*s`).
Every index entry is checked against its trajectory before any model runs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from arforcing.data.actions import nwm_rollout_compat_actions, relative_time, step_actions, training_targets
from arforcing.data.format import DataFormatError, DatasetPaths, Trajectory, load_trajectory, read_eval_index, read_split
from arforcing.data.images import load_frames
from arforcing.data.registry import DatasetSpec

MODES = ("time", "rollout")
ACTION_MODES = ("train", "nwm_compat")


@dataclass(frozen=True)
class HorizonPlan:
    """Horizons in seconds and what they mean in frames and model steps for one mode."""

    mode: str
    horizons_s: tuple[float, ...]
    dataset_fps: int
    rollout_fps: int | None  # None in time mode
    frame_offsets: tuple[int, ...]  # target frame - current frame, per horizon
    steps: tuple[int, ...]  # model calls needed to reach each horizon (time mode: 1)

    @property
    def name(self) -> str:
        return "time" if self.mode == "time" else f"rollout_{self.rollout_fps}fps"

    @property
    def stride(self) -> int:
        """Frames per autoregressive step (rollout mode)."""
        return self.dataset_fps // self.rollout_fps if self.rollout_fps else 0

    @property
    def n_steps(self) -> int:
        return max(self.steps)

    @property
    def max_offset(self) -> int:
        return max(self.frame_offsets)

    def inside_training_length(self, len_traj_pred: int | None) -> list[bool] | None:
        """Per horizon: reachable within the training rollout length? (rollout mode only).

        A training step advances one frame (AR windows at the dataset rate), so the trained range is
        `len_traj_pred` frames; a rollout step at R fps advances `stride` frames.
        """
        if self.mode != "rollout" or not len_traj_pred:
            return None
        return [off <= len_traj_pred for off in self.frame_offsets]


def _integral(value: float, what: str) -> int:
    if value < 1 or abs(value - round(value)) > 1e-9:
        raise ValueError(f"{what} = {value:g} must be a positive whole number")
    return int(round(value))


def make_plan(mode: str, horizons_s: Sequence[float], dataset_fps: float, rollout_fps: int | None = None) -> HorizonPlan:
    """Validate and expand the horizons of one mode (errors name the offending horizon)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")
    hs = tuple(sorted(float(h) for h in horizons_s))
    if not hs or len(set(hs)) != len(hs) or hs[0] <= 0:
        raise ValueError(f"horizons must be distinct positive seconds; got {list(horizons_s)}")
    fps = _integral(dataset_fps, "dataset fps")
    offsets = tuple(_integral(h * fps, f"horizon {h:g} s x dataset fps {fps}") for h in hs)
    if mode == "time":
        return HorizonPlan(mode, hs, fps, None, offsets, tuple(1 for _ in hs))
    if rollout_fps is None or fps % int(rollout_fps) != 0:
        raise ValueError(f"rollout fps {rollout_fps} must divide the dataset fps {fps} (e.g. 4 or 1 for 4 fps data)")
    steps = tuple(_integral(h * rollout_fps, f"horizon {h:g} s x rollout fps {rollout_fps}") for h in hs)
    return HorizonPlan(mode, hs, fps, int(rollout_fps), offsets, steps)


@dataclass(frozen=True)
class Observation:
    """One evaluation unit: the context ends at `curr_time` of trajectory `traj`."""

    uid: str  # "<traj>:<curr_time>:<entry number in the index>", stable under subsetting
    traj: str
    curr_time: int


def generate_index(trajs: dict[str, Trajectory], context_size: int, max_offset: int, stride: int) -> list[tuple]:
    """Entries like NWM's `_build_index`: every `stride`-th current frame with a full future."""
    entries = []
    for name, traj in trajs.items():
        for curr in range(context_size - 1, traj.n_frames - max_offset, stride):
            entries.append((name, curr, -curr, traj.n_frames - curr - 1))
    return entries


def load_observations(
    paths: DatasetPaths,
    plan: HorizonPlan,
    context_size: int,
    *,
    split: str = "test",
    index: str | os.PathLike | None = None,
    index_stride: int = 16,
    max_samples: int | None = None,
) -> tuple[list[Observation], dict[str, Trajectory], dict]:
    """Observations of `split` from its eval index (or a generated one), every entry validated.

    index: None = the split's `time.pkl` / `rollout.pkl` if present, else generated; "generate";
    or a path. max_samples keeps an evenly spaced subset (deterministic). Returns the observations,
    the trajectories they use and a description of the index for the output JSON.
    """
    split_file = paths.split_file(split)
    if not split_file.is_file():
        raise FileNotFoundError(f"{split_file}: the {split!r} split of dataset {paths.dataset!r} does not exist")
    names = read_split(split_file)
    if not names:
        raise ValueError(f"{split_file}: the {split!r} split is empty; nothing to evaluate")
    trajs = {n: load_trajectory(paths.traj_dir(n)) for n in names}
    default = paths.eval_index(split, plan.mode)
    if index is None:
        index = default if default.is_file() else "generate"
    if str(index) == "generate":
        entries, source = generate_index(trajs, context_size, plan.max_offset, index_stride), f"generated (stride {index_stride})"
    else:
        entries, source = read_eval_index(index), str(index)
    if not entries:
        raise ValueError(f"eval index {source} of split {split!r} has no entries (trajectories too short for "
                         f"context {context_size} + {plan.max_offset} future frames?)")
    observations = []
    for i, (traj, curr, _, _) in enumerate(entries):
        if traj not in trajs:
            raise DataFormatError(f"eval index {source}: entry {i} names trajectory {traj!r}, which is not in {split_file}")
        first, last = curr - context_size + 1, curr + plan.max_offset
        if first < 0 or last >= trajs[traj].n_frames:
            raise DataFormatError(
                f"eval index {source}: entry {i} ({traj!r}, curr_time {curr}) needs frames {first}..{last} "
                f"(context {context_size}, horizon {plan.max_offset} frames) but the trajectory has frames "
                f"0..{trajs[traj].n_frames - 1}"
            )
        observations.append(Observation(f"{traj}:{curr}:{i}", traj, curr))
    n_index = len(observations)
    if max_samples is not None and max_samples < len(observations):
        keep = np.unique(np.linspace(0, len(observations) - 1, max_samples).round().astype(np.int64))
        observations = [observations[k] for k in keep]
    used = {o.traj for o in observations}
    info = {"source": source, "split": split, "n_index_entries": n_index, "n_observations": len(observations)}
    return observations, {n: t for n, t in trajs.items() if n in used}, info


@dataclass
class EvalBatch:
    """Images in [-1, 1]. H = number of horizons, N = rollout steps."""

    observations: list[Observation]
    x_cond: torch.Tensor  # (B, K, 3, S, S)
    targets: torch.Tensor  # (B, H, 3, S, S) ground truth at each horizon
    y: torch.Tensor  # time: (B, H, 3) one action per horizon | rollout: (B, N, 3) per step
    rel_t: torch.Tensor  # time: (H,) | rollout: (1,)
    rollout_frames: torch.Tensor | None = None  # (B, N, 3, S, S) GT at every step (videos only)


class BatchBuilder:
    """Loads context, ground truth and actions for a list of observations."""

    def __init__(self, spec: DatasetSpec, plan: HorizonPlan, trajs: dict[str, Trajectory], image_size: int,
                 context_size: int, action_mode: str = "train", workers: int = 0):
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action mode {action_mode!r}; expected one of {', '.join(ACTION_MODES)}")
        self.spec, self.plan, self.trajs = spec, plan, trajs
        self.image_size, self.context_size, self.action_mode, self.workers = image_size, context_size, action_mode, workers

    def _frames(self, obs: Sequence[Observation], offsets: Sequence[int]) -> torch.Tensor:
        files = [self.trajs[o.traj].frame_path(o.curr_time + d) for o in obs for d in offsets]
        return load_frames(files, self.image_size, workers=self.workers).unflatten(0, (len(obs), len(offsets)))

    def _actions(self, o: Observation) -> np.ndarray:
        t, p = self.trajs[o.traj], self.plan
        if p.mode == "time":
            y, _ = training_targets(t.position, t.yaw, o.curr_time, [o.curr_time + d for d in p.frame_offsets], self.spec)
            return y
        if self.action_mode == "nwm_compat":
            return nwm_rollout_compat_actions(t.position, t.yaw, o.curr_time, p.n_steps, p.stride, self.spec)
        window = slice(o.curr_time, o.curr_time + p.n_steps * p.stride + 1)
        return step_actions(t.position[window], t.yaw[window], self.spec, stride=p.stride)

    def build(self, obs: Sequence[Observation], with_rollout_frames: bool = False) -> EvalBatch:
        p = self.plan
        x_cond = self._frames(obs, range(-self.context_size + 1, 1))
        targets = self._frames(obs, p.frame_offsets)
        y = torch.from_numpy(np.stack([self._actions(o) for o in obs])).float()
        if p.mode == "time":
            rel_t = torch.from_numpy(relative_time(p.frame_offsets)).float()
        else:
            rel_t = torch.from_numpy(relative_time([p.stride])).float()
        frames = None
        if with_rollout_frames and p.mode == "rollout":
            frames = self._frames(obs, [p.stride * (k + 1) for k in range(p.n_steps)])
        return EvalBatch(list(obs), x_cond, targets, y, rel_t, frames)


def frame_size(traj: Trajectory) -> tuple[int, int]:
    """(width, height) of a trajectory's first frame, read from the JPEG header only."""
    from PIL import Image

    with Image.open(Path(traj.frame_path(0))) as img:
        return img.size
