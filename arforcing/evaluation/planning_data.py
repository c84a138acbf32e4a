"""What an open-loop planning evaluation runs on: its samples (`PlanTask`, read from the planning
index and checked against the split) and what a planner sees of one (`SampleObservation`: the
frames on disk, their latents seeded by the frames' identity).

`arforcing.evaluation.planning` runs the evaluation on these; the closed-loop evaluation shares
`seed_for`, `split_trajectories` and `horizon_frames`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch

from arforcing.data.format import DataFormatError, DatasetPaths, Trajectory, read_eval_index
from arforcing.data.images import load_frames, open_rgb
from arforcing.data.split import load_split_trajectories
from arforcing.planning.planner import Observation

DECISION_STRIDE = 8  # frames per planning decision (paper appendix: stride 8, goal at +8)


def horizon_frames(seconds: float, fps: float, stride: int = DECISION_STRIDE) -> int:
    """Frames of a planning horizon; must be a whole number of decision strides."""
    frames = seconds * fps
    if frames <= 0 or abs(frames - round(frames)) > 1e-9 or round(frames) % stride:
        raise ValueError(
            f"planning horizon {seconds} s at {fps} fps = {frames:g} frames; expected a positive multiple "
            f"of the {stride}-frame decision stride (at 4 fps: 2, 4, 6, 8, ... s)"
        )
    return int(round(frames))


@dataclass(frozen=True)
class PlanTask:
    """One planning sample: the context ends at frame `curr` of `traj`; `index` is its position
    in the planning index (the key for resuming)."""

    index: int
    traj: str
    curr: int


def seed_for(seed: int, *parts: object) -> int:
    """A 63-bit seed derived from the run seed and a key (horizon, sample index, ...): a sample's
    randomness does not depend on which other samples ran before it (resume-safe)."""
    digest = hashlib.sha256(":".join(str(p) for p in (seed, *parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


class SampleObservation(Observation):
    """A planning sample as a planner sees it: frames of `traj` up to `curr` (clamped at frame 0)
    and the goal frames `goal_indices`, read from disk. Latents of a group of frames are one
    posterior draw seeded by sha256(seed:encode:traj:frame indices), so they are reproducible and
    do not depend on which samples ran before; `key` is the sample's index."""

    def __init__(self, traj: Trajectory, curr: int, goal_indices: list[int], *, seed: int, key: int):
        self.traj, self.curr, self.goal_indices, self.seed, self.key = traj, curr, goal_indices, seed, key

    def _indices(self, n: int) -> list[int]:
        return [max(0, self.curr - n + 1 + i) for i in range(n)]

    def _read(self, indices: list[int]) -> list[np.ndarray]:
        return [np.asarray(open_rgb(self.traj.frame_path(i))) for i in indices]

    def frames(self, n: int) -> list[np.ndarray]:
        return self._read(self._indices(n))

    def goals(self, n: int | None = None) -> list[np.ndarray]:
        return self._read(self.goal_indices if n is None else self.goal_indices[-n:])

    def images(self, n: int, size: int, device) -> torch.Tensor:
        return load_frames([self.traj.frame_path(i) for i in self._indices(n)], size).to(device)

    def goal_images(self, n: int, size: int, device) -> torch.Tensor:
        return load_frames([self.traj.frame_path(i) for i in self.goal_indices[-n:]], size).to(device)

    def _encode(self, tokenizer, size: int, indices: list[int], device) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed_for(self.seed, "encode", self.traj.name, *indices))
        return tokenizer.encode(load_frames([self.traj.frame_path(i) for i in indices], size).to(device),
                                generator=gen)

    def latents(self, tokenizer, size: int, n: int, device) -> torch.Tensor:
        return self._encode(tokenizer, size, self._indices(n), device)

    def goal_latents(self, tokenizer, size: int, n: int, device) -> torch.Tensor:
        return self._encode(tokenizer, size, self.goal_indices[-n:], device)


def goal_indices(curr: int, horizon: int, stride: int = DECISION_STRIDE) -> list[int]:
    """The goals of a horizon: the frame after every decision stride, and the final frame."""
    return list(range(curr + stride, curr + horizon, stride)) + [curr + horizon]


def evenly_spaced(items: list, limit: int | None) -> list:
    """`limit` items spread evenly over `items` (all of them when limit is None or large)."""
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be >= 1, got {limit}")
    if limit is None or limit >= len(items):
        return items
    keep = np.unique(np.linspace(0, len(items) - 1, limit).round().astype(np.int64))
    return [items[k] for k in keep]


def split_trajectories(paths: DatasetPaths, split: str) -> dict[str, Trajectory]:
    """The validated trajectories of `split`; an empty split is an error."""
    trajs = {t.name: t for t in load_split_trajectories(paths, split)}
    if not trajs:
        raise ValueError(f"{paths.split_file(split)}: the {split!r} split of dataset {paths.dataset!r} is empty; "
                         "nothing to plan")
    return trajs


def load_planning_tasks(
    paths: DatasetPaths, context_size: int, *, split: str = "test", index: str | None = None,
    index_stride: int = 16, limit: int | None = None,
) -> tuple[list[PlanTask], dict[str, Trajectory], dict]:
    """Planning samples of `split`: its `navigation_eval.pkl` (or `index` = a path / "generate").

    Every entry is checked before any work: its trajectory is in the split, the K context frames
    and the goal range (curr + max_goal) lie inside the trajectory, and the first decision's goal
    (curr + 8) exists. `limit` keeps an evenly spaced subset. Returns tasks, trajectories, index info.
    """
    split_file = paths.split_file(split)
    trajs = split_trajectories(paths, split)
    default = paths.eval_index(split, "navigation_eval")
    index = index or (str(default) if default.is_file() else "generate")
    if index == "generate":
        entries = [(n, c, DECISION_STRIDE, DECISION_STRIDE) for n, t in trajs.items()
                   for c in range(context_size - 1, t.n_frames - DECISION_STRIDE, index_stride)]
        source = f"generated (stride {index_stride}, goal +{DECISION_STRIDE})"
    else:
        entries, source = read_eval_index(index), index
    if not entries:
        raise ValueError(f"planning index {source} of split {split!r} has no entries")
    tasks = []
    for i, (name, curr, _, max_goal) in enumerate(entries):
        if name not in trajs:
            raise DataFormatError(f"planning index {source}: entry {i} names trajectory {name!r}, not in {split_file}")
        n = trajs[name].n_frames
        last = curr + max(max_goal, DECISION_STRIDE)
        if curr - context_size + 1 < 0 or last >= n:
            raise DataFormatError(
                f"planning index {source}: entry {i} ({name!r}, curr_time {curr}, max_goal {max_goal}) needs frames "
                f"{curr - context_size + 1}..{last} (context {context_size}, goal >= +{DECISION_STRIDE}) but the "
                f"trajectory has frames 0..{n - 1}"
            )
        tasks.append(PlanTask(i, name, curr))
    n_index = len(tasks)
    tasks = evenly_spaced(tasks, limit)
    return tasks, trajs, {"source": source, "split": split, "n_index_entries": n_index, "n_samples": len(tasks)}
