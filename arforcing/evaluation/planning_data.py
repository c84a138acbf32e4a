"""What an open-loop planning evaluation runs on: its samples (`PlanTask`, read from the planning
index and checked against the split), the frames and latents of those samples (`PlanningData`,
`FramePlanningData`) and the world model as planning sees it (`PlanningModel`).

`arforcing.evaluation.planning` runs the evaluation on these; the closed-loop evaluation shares
`PlanningModel`, `seed_for`, `split_trajectories` and `horizon_frames`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from PIL import Image

from arforcing.data.actions import relative_poses
from arforcing.data.format import DataFormatError, DatasetPaths, Trajectory, read_eval_index
from arforcing.data.images import load_frames
from arforcing.data.registry import DatasetSpec
from arforcing.data.split import load_split_trajectories
from arforcing.planning.cem import Predictor
from arforcing.planning.costs import PlanningCost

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


class PlanningData(Protocol):
    """What the evaluation reads (see `FramePlanningData`)."""

    def latents(self, traj: str, indices: list[int]) -> torch.Tensor:
        """(N, C, h, w) latents of frames `indices`."""

    def goals(self, cost: PlanningCost, traj: str, indices: list[int]) -> torch.Tensor:
        """(N, ...) goal representations of frames `indices`, prepared for `cost`."""

    def gt_poses(self, traj: str, curr: int, indices: list[int]) -> np.ndarray:
        """(N, 3) poses of frames `indices` in frame `curr`: x, y in spacing units, wrapped dyaw."""


def seed_for(seed: int, *parts: object) -> int:
    """A 63-bit seed derived from the run seed and a key (horizon, sample index, ...): a sample's
    randomness does not depend on which other samples ran before it (resume-safe)."""
    digest = hashlib.sha256(":".join(str(p) for p in (seed, *parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


@dataclass
class PlanningModel:
    """A world model as planning sees it: latent-level `predict`, its tokenizer and geometry.
    `identity` (checkpoint path, weights hash, sampler, ...) goes into the output JSON."""

    predict: Predictor
    tokenizer: object
    image_size: int
    context_size: int
    latent_shape: tuple[int, int, int]
    device: torch.device
    identity: dict


class FramePlanningData:
    """`PlanningData` over trajectories on disk: JPEG frames through the image pipeline, encoded
    with the model's tokenizer (posterior draws seeded by the frames' identity, so reproducible)."""

    def __init__(self, trajs: dict[str, Trajectory], spec: DatasetSpec, model: PlanningModel, seed: int = 0):
        self.trajs, self.spec, self.model, self.seed = trajs, spec, model, seed

    def _images(self, traj: str, indices: list[int]) -> torch.Tensor:
        t = self.trajs[traj]
        return load_frames([t.frame_path(i) for i in indices], self.model.image_size)

    def latents(self, traj: str, indices: list[int]) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed_for(self.seed, "encode", traj, *indices))
        return self.model.tokenizer.encode(self._images(traj, indices).to(self.model.device), generator=gen)

    def goals(self, cost: PlanningCost, traj: str, indices: list[int]) -> torch.Tensor:
        if cost.uses_images:
            return cost.goal_from_image(self._images(traj, indices).to(self.model.device))
        return cost.goal_from_latent(self.latents(traj, indices))

    def gt_poses(self, traj: str, curr: int, indices: list[int]) -> np.ndarray:
        t = self.trajs[traj]
        return relative_poses(t.position, t.yaw, curr, indices, self.spec)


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


def check_compatible(model: PlanningModel, trajs: dict[str, Trajectory], dataset: str) -> None:
    """Refuse a checkpoint whose input the dataset cannot feed (before any long work)."""
    first = next(iter(trajs.values()))
    with Image.open(first.frame_path(0)) as img:
        width, height = img.size
    if width < model.image_size and height < model.image_size:
        raise ValueError(f"dataset {dataset!r} frames are {width}x{height}, smaller than the checkpoint's "
                         f"{model.image_size}x{model.image_size} input: planning would upsample every frame")
    got = tuple(model.tokenizer.latent_shape(model.image_size))
    if got != tuple(model.latent_shape):
        raise ValueError(f"tokenizer latents {got} at {model.image_size} px do not match the checkpoint's "
                         f"input {tuple(model.latent_shape)}")
