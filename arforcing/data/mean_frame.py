"""The mean frame of a dataset split: the pixel mean of its frames through the standard image pipeline.

`mean_training_frame` averages one dataset's split (an evenly spaced subset when it is large, cached
by the split file's content); `pooled_mean_frame` pools several datasets weighted by their frames.
It is the evaluation's `mean_frame` baseline (`arforcing.evaluation.baselines`) and the world
metrics' reference frame (`arforcing.metrics.world_probe`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from arforcing.data.format import DatasetPaths, load_trajectory, read_split
from arforcing.data.images import load_frames
from arforcing.utils.io import atomic_path, atomic_write_json


@dataclass(frozen=True)
class MeanFrameInfo:
    split: str
    image_size: int
    n_trajectories: int
    n_frames_total: int
    n_frames_used: int
    split_sha256: str
    datasets: tuple[str, ...] = ()  # whose train splits were averaged


def _frame_subset(counts: Sequence[int], max_frames: int | None) -> list[tuple[int, int]]:
    """(trajectory index, frame index) pairs: every frame, or `max_frames` evenly spaced ones."""
    pairs = [(t, i) for t, n in enumerate(counts) for i in range(n)]
    if max_frames is None or len(pairs) <= max_frames:
        return pairs
    keep = np.linspace(0, len(pairs) - 1, max_frames).round().astype(np.int64)
    return [pairs[k] for k in np.unique(keep)]


def mean_training_frame(
    paths: DatasetPaths,
    image_size: int,
    *,
    split: str = "train",
    max_frames: int | None = 4000,
    cache_dir: str | Path | None = None,
    workers: int = 0,
) -> tuple[torch.Tensor, MeanFrameInfo]:
    """Pixel mean of the `split` frames (through the standard image pipeline) -> `(3, S, S)` in [-1, 1].

    With more than `max_frames` frames an evenly spaced subset is averaged (deterministic). With
    `cache_dir`, the result is stored there keyed by the split file's content, size and subset.
    """
    split_file = paths.split_file(split)
    if not split_file.is_file():
        raise FileNotFoundError(f"{split_file}: {split} split file does not exist (needed for the mean_frame baseline)")
    names = read_split(split_file)
    if not names:
        raise ValueError(f"{split_file}: the {split} split is empty; the mean_frame baseline needs training frames "
                         "(evaluate with --baselines copy_last)")
    split_sha = hashlib.sha256(split_file.read_bytes()).hexdigest()
    key = hashlib.sha256(f"{paths.dataset}|{split_sha}|{image_size}|{max_frames}".encode()).hexdigest()[:16]
    cached = Path(cache_dir) / f"mean_frame_{paths.dataset}_{image_size}px_{key}" if cache_dir else None
    if cached is not None and (cached / "mean.npy").is_file() and (cached / "info.json").is_file():
        stored = json.loads((cached / "info.json").read_text())
        info = MeanFrameInfo(**{**stored, "datasets": tuple(stored.get("datasets", (paths.dataset,)))})
        return torch.from_numpy(np.load(cached / "mean.npy")), info

    trajs = [load_trajectory(paths.traj_dir(n)) for n in names]
    subset = _frame_subset([t.n_frames for t in trajs], max_frames)
    total = torch.zeros(3, image_size, image_size, dtype=torch.float64)
    for start in range(0, len(subset), 256):  # bounded memory for big splits
        chunk = subset[start : start + 256]
        frames = load_frames([trajs[t].frame_path(i) for t, i in chunk], image_size, workers=workers)
        total += frames.double().sum(dim=0)
    mean = (total / len(subset)).float()
    info = MeanFrameInfo(split, image_size, len(trajs), sum(t.n_frames for t in trajs), len(subset), split_sha,
                         datasets=(paths.dataset,))
    if cached is not None:
        # info first: mean.npy is what marks the cache entry complete
        atomic_write_json(cached / "info.json", asdict(info))
        with atomic_path(cached / "mean.npy") as tmp, open(tmp, "wb") as f:
            np.save(f, mean.numpy())
    return mean, info


def pooled_mean_frame(
    paths: Sequence[DatasetPaths],
    image_size: int,
    *,
    split: str = "train",
    max_frames: int | None = 4000,
    cache_dir: str | Path | None = None,
) -> tuple[torch.Tensor, MeanFrameInfo]:
    """The mean frame of several datasets' `split`s, each weighted by the frames it averaged.

    Every dataset is averaged (and cached) on its own by `mean_training_frame`, with at most
    `max_frames` frames each; the pooled mean weighs them by those frame counts, so it equals the
    mean over all averaged frames.
    """
    if not paths:
        raise ValueError("pooled_mean_frame needs at least one dataset")
    parts = [mean_training_frame(p, image_size, split=split, max_frames=max_frames, cache_dir=cache_dir)
             for p in paths]
    if len(parts) == 1:
        return parts[0]
    used = [info.n_frames_used for _, info in parts]
    mean = sum(m.double() * n for (m, _), n in zip(parts, used)) / sum(used)
    sha = hashlib.sha256("|".join(info.split_sha256 for _, info in parts).encode()).hexdigest()
    info = MeanFrameInfo(split, image_size, sum(i.n_trajectories for _, i in parts),
                         sum(i.n_frames_total for _, i in parts), sum(used), sha,
                         datasets=tuple(p.dataset for p in paths))
    return mean.float(), info
