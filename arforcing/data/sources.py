"""Frame sources: where the sample builders get frames (and poses) from.

A `FrameSource` answers three questions about a dataset's trajectories:
- `frames(traj_name, indices) -> (N, C, H, W) float32`: images in [-1, 1] (`ImageFrameSource`,
  from the JPEGs through the image pipeline) or latents (`LatentFrameSource`, from a latent cache);
- `n_frames(traj_name) -> int`;
- `trajectory(traj_name) -> Trajectory` (positions (T, 2) and yaw (T,), float64).
The sample builders only ever use this interface, so training and evaluation read JPEGs or a
latent cache without knowing which.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Protocol, Sequence, runtime_checkable

import torch

from arforcing.data.format import DatasetPaths, Trajectory, load_trajectory
from arforcing.data.images import load_frame


@runtime_checkable
class FrameSource(Protocol):
    def frames(self, traj_name: str, indices: Sequence[int]) -> torch.Tensor: ...

    def n_frames(self, traj_name: str) -> int: ...

    def trajectory(self, traj_name: str) -> Trajectory: ...


def _check_indices(name: str, indices: Sequence[int], n: int) -> list[int]:
    idx = [int(i) for i in indices]
    bad = [i for i in idx if not 0 <= i < n]
    if bad:
        raise IndexError(f"trajectory {name!r}: frame index {bad[0]} out of range 0..{n - 1} ({len(bad)} bad)")
    return idx


class ImageFrameSource:
    """Frames decoded from `paths.data_dir/<traj>/<i>.jpg` -> float32 (N, 3, size, size) in [-1, 1].

    Trajectories (poses) are loaded and validated once and kept. `cache_frames > 0` keeps that
    many decoded frames in an LRU cache (per process: each DataLoader worker has its own), which
    pays off when samples overlap, as consecutive context windows do.
    """

    def __init__(self, paths: DatasetPaths, size: int, cache_frames: int = 0):
        if size < 1:
            raise ValueError(f"image size must be >= 1, got {size}")
        self.paths = paths
        self.size = int(size)
        self.cache_frames = int(cache_frames)
        self._trajectories: dict[str, Trajectory] = {}
        self._cache: OrderedDict[tuple[str, int], torch.Tensor] = OrderedDict()

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (3, self.size, self.size)

    def trajectory(self, traj_name: str) -> Trajectory:
        traj = self._trajectories.get(traj_name)
        if traj is None:
            traj = load_trajectory(self.paths.traj_dir(traj_name))
            self._trajectories[traj_name] = traj
        return traj

    def n_frames(self, traj_name: str) -> int:
        return self.trajectory(traj_name).n_frames

    def _frame(self, traj: Trajectory, i: int) -> torch.Tensor:
        if not self.cache_frames:
            return load_frame(traj.frame_path(i), self.size)
        key = (traj.name, i)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        frame = load_frame(traj.frame_path(i), self.size)
        self._cache[key] = frame
        if len(self._cache) > self.cache_frames:
            self._cache.popitem(last=False)
        return frame

    def frames(self, traj_name: str, indices: Sequence[int]) -> torch.Tensor:
        traj = self.trajectory(traj_name)
        idx = _check_indices(traj_name, indices, traj.n_frames)
        if not idx:
            return torch.empty((0, *self.frame_shape))
        return torch.stack([self._frame(traj, i) for i in idx])

    def __repr__(self) -> str:
        return f"ImageFrameSource({self.paths!r}, size={self.size})"


class LatentFrameSource:
    """Frames read from a `latent_cache.LatentCache` (float16/float32 on disk -> float32 tensors)."""

    def __init__(self, cache):
        self.cache = cache

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return tuple(self.cache.latent_shape)

    def trajectory(self, traj_name: str) -> Trajectory:
        return self.cache.trajectory(traj_name)

    def n_frames(self, traj_name: str) -> int:
        return self.cache.n_frames(traj_name)

    def frames(self, traj_name: str, indices: Sequence[int]) -> torch.Tensor:
        return self.cache.frames(traj_name, indices)

    def __repr__(self) -> str:
        return f"LatentFrameSource({self.cache!r})"
