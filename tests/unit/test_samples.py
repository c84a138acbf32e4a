"""Sample builders over frame sources: determinism, NWM's goal sampling, y / rel_t, the JPEG source."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from arforcing.data import actions
from arforcing.data.format import DataFormatError, DatasetPaths, Trajectory, write_trajectory
from arforcing.data.images import load_frame
from arforcing.data.registry import get_dataset
from arforcing.data.samples import (
    ARWindowSamples,
    ConcatSamples,
    ParallelSamples,
    enumerate_samples,
)
from arforcing.data.sources import FrameSource, ImageFrameSource

SPEC = get_dataset("recon")


def _walk(T: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.2, T)) + 3.0  # crosses +-pi
    step = 0.25 * (1 + 0.3 * rng.random(T))
    pos = np.cumsum(np.stack([np.cos(yaw) * step, np.sin(yaw) * step], -1), axis=0)
    return pos, np.angle(np.exp(1j * yaw))


class ArraySource:
    """In-memory FrameSource: frame i of trajectory k is the constant image 1000*k + i (1 channel)."""

    def __init__(self, lengths: dict[str, int], poses: dict[str, tuple] | None = None):
        self.trajs = {}
        for k, (name, T) in enumerate(lengths.items()):
            pos, yaw = poses[name] if poses and name in poses else _walk(T, k)
            self.trajs[name] = (k, Trajectory(name, pos, yaw, T, Path("/nonexistent") / name))

    def frames(self, name, indices):
        k, traj = self.trajs[name]
        idx = torch.as_tensor(list(indices), dtype=torch.float32)
        assert idx.numel() == 0 or (idx.min() >= 0 and idx.max() < traj.n_frames)
        return (1000 * k + idx).view(-1, 1, 1, 1).expand(-1, 1, 2, 2).clone()

    def n_frames(self, name):
        return self.trajs[name][1].n_frames

    def trajectory(self, name):
        return self.trajs[name][1]


def _frame_ids(x: torch.Tensor) -> list[int]:
    return [int(v) % 1000 for v in x[:, 0, 0, 0]]


@pytest.fixture
def source():
    return ArraySource({"a": 90, "b": 75, "c": 130})


# --------------------------------------------------------------------------- enumeration
def test_enumeration_follows_nwm_and_reports_short_trajectories(source):
    index = enumerate_samples(source, ["a", "b", "c"], context_size=4, len_traj_pred=64)
    assert len(index) == (90 - 64 - 3) + (75 - 64 - 3) + (130 - 64 - 3)
    first = index[0]
    assert (first.traj_name, first.curr_time, first.min_goal, first.max_goal) == ("a", 3, -3, 64)
    assert all(s.min_goal == max(-64, -s.curr_time) and s.max_goal == min(64, source.n_frames(s.traj_name) - 1 - s.curr_time)
               for s in index)
    short = ArraySource({"ok": 80, "tiny": 20, "small": 67})
    with pytest.raises(DataFormatError, match=r"2 of 3 trajectories are too short.*tiny \(20 frames\)"):
        enumerate_samples(short, ["ok", "tiny", "small"], context_size=4, len_traj_pred=64)
    logged = []
    kept = enumerate_samples(short, ["ok", "tiny", "small"], context_size=4, len_traj_pred=64,
                             skip_short=True, log=logged.append)
    assert {s.traj_name for s in kept} == {"ok"} and "skipped 2 of 3" in logged[0]


# --------------------------------------------------------------------------- parallel
def test_parallel_items_shapes_targets_and_actions(source):
    ds = ParallelSamples(source, SPEC, ["a", "b", "c"], goals_per_obs=4, seed=7)
    assert isinstance(source, FrameSource)
    for i in range(0, len(ds), 9):
        item = ds[i]
        s = ds.index[i]
        assert item["x_cond"].shape == (4, 1, 2, 2) and item["x_target"].shape == (4, 1, 2, 2)
        assert item["y"].shape == (4, 3) and item["rel_t"].shape == (4,)
        assert item["y"].dtype == torch.float32 and item["goal_offset"].dtype == torch.int64
        off = item["goal_offset"].numpy()
        T = source.n_frames(s.traj_name)
        assert off.min() >= -64 and off.max() <= 64
        goals = s.curr_time + off
        assert goals.min() >= 0 and goals.max() <= T - 1
        assert _frame_ids(item["x_cond"]) == list(range(s.curr_time - 3, s.curr_time + 1))
        assert _frame_ids(item["x_target"]) == goals.tolist()
        traj = source.trajectory(s.traj_name)
        y, rel_t = actions.training_targets(traj.position, traj.yaw, s.curr_time, goals, SPEC)
        assert torch.equal(item["y"], torch.from_numpy(y).float())
        assert torch.equal(item["rel_t"], torch.from_numpy(off / 128.0).float())
        assert item["curr_time"].item() == s.curr_time and ds.names[item["traj_index"].item()] == s.traj_name


def test_parallel_draws_depend_only_on_seed_epoch_index(source):
    ds = ParallelSamples(source, SPEC, ["a", "b", "c"], seed=3)
    twin = ParallelSamples(source, SPEC, ["a", "b", "c"], seed=3)
    for e in (0, 5):
        ds.set_epoch(e)
        twin.set_epoch(e)
        for i in (0, 17, len(ds) - 1):
            a, b = ds[i], twin[i]
            assert all(torch.equal(a[k], b[k]) for k in a)
    ds.set_epoch(0)
    e0 = [ds.goal_offsets(i).tolist() for i in range(20)]
    ds.set_epoch(1)
    e1 = [ds.goal_offsets(i).tolist() for i in range(20)]
    assert e0 != e1
    ds.set_epoch(0)
    assert [ds.goal_offsets(i).tolist() for i in range(20)] == e0
    other_seed = ParallelSamples(source, SPEC, ["a", "b", "c"], seed=4)
    assert [other_seed.goal_offsets(i).tolist() for i in range(20)] != e0


def test_parallel_offsets_cover_the_inclusive_clipped_range(source):
    ds = ParallelSamples(source, SPEC, ["a"], goals_per_obs=4, seed=0)
    assert (ds.index[0].min_goal, ds.index[0].max_goal) == (-3, 64)
    seen = set()
    for e in range(400):
        ds.set_epoch(e)
        seen.update(ds.goal_offsets(0).tolist())
    assert min(seen) == -3 and max(seen) == 64 and len(seen) == 68  # every integer in [-3, 64]


def test_next_frame_share_draws_that_share_of_targets_at_offset_one(source):
    plain = ParallelSamples(source, SPEC, ["a", "b", "c"], goals_per_obs=4, seed=5)
    mixed = ParallelSamples(source, SPEC, ["a", "b", "c"], goals_per_obs=4, seed=5, next_frame_share=0.5)
    only = ParallelSamples(source, SPEC, ["a", "b", "c"], goals_per_obs=4, seed=5, next_frame_share=1.0)
    offsets = np.concatenate([mixed.goal_offsets(i) for i in range(len(mixed))])
    share = (offsets == 1).mean()
    assert 0.4 < share < 0.6 and len(set(offsets.tolist())) > 10  # the rest still spans the window
    assert all((only.goal_offsets(i) == 1).all() for i in range(len(only)))
    # the uniform draws are the same ones: an offset differs only where it was replaced by +1
    for i in range(len(plain)):
        a, b = plain.goal_offsets(i), mixed.goal_offsets(i)
        assert ((a == b) | (b == 1)).all()
    item = only[0]
    assert torch.allclose(item["rel_t"], torch.full((4,), 1 / 128))
    with pytest.raises(ValueError, match="next_frame_share"):
        ParallelSamples(source, SPEC, ["a"], next_frame_share=1.5)


def test_dataloader_collates_and_concat_propagates_epoch(source):
    a = ParallelSamples(source, SPEC, ["a"], seed=0)
    b = ARWindowSamples(source, SPEC, ["b", "c"], len_traj_pred=16)
    cat = ConcatSamples([a, b])
    cat.set_epoch(9)
    assert a.epoch == 9 and b.epoch == 9
    batch = next(iter(DataLoader(a, batch_size=3)))
    assert batch["x_cond"].shape == (3, 4, 1, 2, 2) and batch["y"].shape == (3, 4, 3) and batch["rel_t"].shape == (3, 4)


# --------------------------------------------------------------------------- AR windows
def test_ar_window_per_step_actions(source):
    ds = ARWindowSamples(source, SPEC, ["a", "c"], len_traj_pred=16)
    assert len(ds) == (90 - 16 - 3) + (130 - 16 - 3)
    for i in (0, 40, len(ds) - 1):
        item, s = ds[i], ds.index[i]
        c = s.curr_time
        assert item["x_target"].shape == (16, 1, 2, 2) and item["y"].shape == (16, 3)
        assert _frame_ids(item["x_target"]) == list(range(c + 1, c + 17))
        traj = source.trajectory(s.traj_name)
        # independent check: step j is the training target of frame c+j+1 seen from frame c+j
        for j in (0, 7, 15):
            y, rel = actions.training_targets(traj.position, traj.yaw, c + j, [c + j + 1], SPEC)
            assert torch.allclose(item["y"][j].double(), torch.from_numpy(y[0]), atol=1e-6)
        assert torch.equal(item["rel_t"], torch.full((16,), 1 / 128))
        assert ds[i]["y"].equal(item["y"])


# --------------------------------------------------------------------------- JPEG source
def test_image_frame_source_reads_the_pipeline(tmp_path):
    root = tmp_path / "root"
    rng = np.random.default_rng(0)
    for k, T in enumerate((70, 72)):
        pos, yaw = _walk(T, k)
        frames = rng.integers(0, 256, (T, 24, 32, 3), dtype=np.uint8)
        write_trajectory(root / "toy" / f"t{k}", frames, pos, yaw)
    src = ImageFrameSource(DatasetPaths(root, "toy"), size=16, cache_frames=8)
    assert src.n_frames("t1") == 72
    x = src.frames("t1", [0, 5, 71])
    assert x.shape == (3, 3, 16, 16) and x.dtype == torch.float32
    assert torch.equal(x[1], load_frame(root / "toy" / "t1" / "5.jpg", 16))
    assert torch.equal(src.frames("t1", [5])[0], x[1])  # served from the LRU cache, same values
    np.testing.assert_array_equal(src.trajectory("t0").position, _walk(70, 0)[0])
    with pytest.raises(IndexError, match="frame index 72 out of range"):
        src.frames("t1", [72])
    ds = ParallelSamples(src, SPEC, ["t0", "t1"], len_traj_pred=64)
    assert len(ds) == (70 - 67) + (72 - 67)
    item = ds[1]
    assert item["x_cond"].shape == (4, 3, 16, 16) and item["x_target"].shape == (4, 3, 16, 16)
    assert torch.equal(item["x_target"][0], load_frame(root / "toy" / "t0" / f"{4 + item['goal_offset'][0].item()}.jpg", 16))
