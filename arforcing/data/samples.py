"""Sample builders: torch Datasets over a `FrameSource`, one dict of tensors per item.

Training
- `ParallelSamples` (NWM's parallel supervision): K context frames ending at `curr_time` and
  `goals_per_obs` targets at offsets drawn uniformly (with replacement) from the integers
  [min_goal, max_goal] of that sample, as NWM's TrainingDataset does
  (`np.random.randint(min_goal, max_goal + 1, goals_per_obs)`). The per-sample bounds are NWM's
  clipping to the trajectory: `min_goal = max(min_dist, -curr_time)` (a past target may be any
  earlier frame, down to frame 0), `max_goal = min(max_dist, T - 1 - curr_time)`. NWM enumerates
  `curr_time` in `range(K - 1, T - len_traj_pred, stride)` with len_traj_pred = 64 in its config,
  which keeps every sample 64 future frames from the end (so max_goal is always 64 there).
  Item: `x_cond (K,C,H,W)`, `x_target (G,C,H,W)`, `y (G,3)`, `rel_t (G,)` = offset/128,
  `goal_offset (G,)`, `traj_index ()`, `curr_time ()`.
- `ARWindowSamples`: K context frames + the next L frames with per-step actions (pose of frame
  k in frame k-1, normalised like training; `actions.step_actions`) and rel_t = 1/128.
  Item: `x_cond (K,...)`, `x_target (L,...)`, `y (L,3)`, `rel_t (L,)`, `traj_index`, `curr_time`.

Randomness is a function of (seed, dataset name, epoch, index) only; `set_epoch(e)` selects
the epoch, so a resumed run draws exactly the same samples. All floats are float32, integers int64.
"""

from __future__ import annotations

import sys
import zlib
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset

from arforcing.data import actions
from arforcing.data.format import DataFormatError
from arforcing.data.registry import DatasetSpec


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


class SampleIndex(NamedTuple):
    """One usable sample: trajectory position in `names`, its name, the current frame, goal bounds."""

    traj_index: int
    traj_name: str
    curr_time: int
    min_goal: int
    max_goal: int


def enumerate_samples(
    source,
    names: Sequence[str],
    *,
    context_size: int,
    len_traj_pred: int,
    traj_stride: int = 1,
    min_dist: int = -64,
    max_dist: int = 64,
    skip_short: bool = False,
    log: Callable[[str], None] = _stderr,
) -> list[SampleIndex]:
    """The usable (trajectory, curr_time) pairs, as NWM's `_build_index` makes them.

    curr_time runs over `range(context_size - 1, T - len_traj_pred, traj_stride)`. A trajectory
    with no such time (T < context_size + len_traj_pred) is an error naming it and the length it
    needs; with `skip_short` it is left out and the number skipped is logged.
    """
    if context_size < 1 or len_traj_pred < 0 or traj_stride < 1:
        raise ValueError(f"context_size >= 1, len_traj_pred >= 0, traj_stride >= 1 expected; got "
                         f"{context_size}, {len_traj_pred}, {traj_stride}")
    out: list[SampleIndex] = []
    short = []
    for ti, name in enumerate(names):
        T = source.n_frames(name)
        times = range(context_size - 1, T - len_traj_pred, traj_stride)
        if not len(times):
            short.append(f"{name} ({T} frames)")
            continue
        for t in times:
            out.append(SampleIndex(ti, name, t, max(min_dist, -t), min(max_dist, T - t - 1)))
    if short:
        need = context_size + len_traj_pred
        msg = (f"{len(short)} of {len(names)} trajectories are too short for any sample (a sample needs "
               f"{need} frames: {context_size} context + {len_traj_pred} ahead): " + ", ".join(short[:10])
               + (" ..." if len(short) > 10 else ""))
        if not skip_short:
            raise DataFormatError(msg + " (pass skip_short / --skip-short to leave them out)")
        log("skipped " + msg)
    if not out:
        raise DataFormatError(f"no usable samples in {len(names)} trajectories")
    return out


class _Samples(Dataset):
    """Shared plumbing: the source, the dataset spec, the epoch and the per-item RNG."""

    def __init__(self, source, spec: DatasetSpec, context_size: int, seed: int):
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.source = source
        self.spec = spec
        self.context_size = int(context_size)
        self.seed = int(seed)
        self.epoch = 0
        self._salt = zlib.crc32(spec.name.encode())  # distinct draws per dataset in a concat

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self._salt, self.epoch, int(index)])

    def _context(self, curr: int) -> list[int]:
        return list(range(curr - self.context_size + 1, curr + 1))

    def _poses(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        traj = self.source.trajectory(name)
        return traj.position, traj.yaw


def _f32(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def _i64(v) -> torch.Tensor:
    return torch.as_tensor(v, dtype=torch.int64)


class ParallelSamples(_Samples):
    """NWM parallel supervision (see the module docstring for the exact sampling rule)."""

    def __init__(self, source, spec: DatasetSpec, names: Sequence[str], *, context_size: int = 4,
                 goals_per_obs: int = 4, min_dist: int = -64, max_dist: int = 64, len_traj_pred: int = 64,
                 traj_stride: int = 1, seed: int = 0, skip_short: bool = False, next_frame_share: float = 0.0,
                 log: Callable[[str], None] = _stderr):
        super().__init__(source, spec, context_size, seed)
        if goals_per_obs < 1 or min_dist > max_dist:
            raise ValueError(f"goals_per_obs >= 1 and min_dist <= max_dist expected; got {goals_per_obs}, "
                             f"[{min_dist}, {max_dist}]")
        if not 0.0 <= next_frame_share <= 1.0:
            raise ValueError(f"next_frame_share must be in [0, 1], got {next_frame_share}")
        self.names = list(names)
        self.goals_per_obs = int(goals_per_obs)
        self.next_frame_share = float(next_frame_share)
        self.index = enumerate_samples(source, self.names, context_size=context_size, len_traj_pred=len_traj_pred,
                                       traj_stride=traj_stride, min_dist=min_dist, max_dist=max_dist,
                                       skip_short=skip_short, log=log)

    def __len__(self) -> int:
        return len(self.index)

    def goal_offsets(self, index: int) -> np.ndarray:
        """The (G,) target offsets item `index` draws in the current epoch."""
        s = self.index[index]
        rng = self._rng(index)
        offsets = rng.integers(s.min_goal, s.max_goal + 1, size=self.goals_per_obs)
        if self.next_frame_share > 0 and s.max_goal >= 1:
            # a share of the targets is the rollout's own transition: one frame ahead
            offsets[rng.random(self.goals_per_obs) < self.next_frame_share] = 1
        return offsets

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s = self.index[index]
        offsets = self.goal_offsets(index)
        goals = s.curr_time + offsets
        frames = self.source.frames(s.traj_name, self._context(s.curr_time) + goals.tolist())
        position, yaw = self._poses(s.traj_name)
        y, rel_t = actions.training_targets(position, yaw, s.curr_time, goals, self.spec)
        return {
            "x_cond": frames[: self.context_size],
            "x_target": frames[self.context_size :],
            "y": _f32(y),
            "rel_t": _f32(rel_t),
            "goal_offset": _i64(offsets),
            "traj_index": _i64(s.traj_index),
            "curr_time": _i64(s.curr_time),
        }


class ARWindowSamples(_Samples):
    """K context frames and the next L frames with per-step actions; deterministic (no draws)."""

    def __init__(self, source, spec: DatasetSpec, names: Sequence[str], *, context_size: int = 4,
                 len_traj_pred: int = 16, traj_stride: int = 1, seed: int = 0, skip_short: bool = False,
                 log: Callable[[str], None] = _stderr):
        super().__init__(source, spec, context_size, seed)
        if len_traj_pred < 1:
            raise ValueError(f"len_traj_pred must be >= 1, got {len_traj_pred}")
        self.names = list(names)
        self.len_traj_pred = int(len_traj_pred)
        self.index = enumerate_samples(source, self.names, context_size=context_size, len_traj_pred=len_traj_pred,
                                       traj_stride=traj_stride, skip_short=skip_short, log=log)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s = self.index[index]
        L, c = self.len_traj_pred, s.curr_time
        frames = self.source.frames(s.traj_name, self._context(c) + list(range(c + 1, c + L + 1)))
        position, yaw = self._poses(s.traj_name)
        y = actions.step_actions(position[c : c + L + 1], yaw[c : c + L + 1], self.spec)
        return {
            "x_cond": frames[: self.context_size],
            "x_target": frames[self.context_size :],
            "y": _f32(y),
            "rel_t": _f32(actions.relative_time(np.ones(L))),
            "traj_index": _i64(s.traj_index),
            "curr_time": _i64(c),
        }


class ConcatSamples(ConcatDataset):
    """Several sample sets (e.g. one per dataset) as one; `set_epoch` reaches every part."""

    def set_epoch(self, epoch: int) -> None:
        for d in self.datasets:
            if hasattr(d, "set_epoch"):
                d.set_epoch(epoch)
