"""An inverse-dynamics model (IDM): which step action turns frame k-1 into frame k?

The network is a per-frame CNN encoder shared by both frames, and a head on the two encoder maps
and their difference that regresses the step action. The encoder's spatially averaged output is
also the frame embedding for the distribution distances (`arforcing.metrics.world_metrics`).

Actions are the project's step actions (`arforcing.data.actions.step_actions`: pose of frame k in
frame k-1's coordinates) in metres and radians, `(dx, dy, dyaw)`: the normalised training units
divide by each dataset's waypoint spacing, so the same image motion would mean different numbers
in different environments. The network predicts them standardised by the training pairs' mean and
standard deviation.

Training sees only real frames: consecutive pairs, their mirror images (flip left-right, negate dy
and dyaw), and a few still pairs (one frame twice, action zero: what a robot standing still sees in
a static world). Robot logs rarely stop, so without still pairs the IDM's reading of an unchanging
view, which is what a frozen or copy-last rollout shows, would be an extrapolation.

Every random choice comes from one seeded `torch.Generator`, so a seed gives bitwise the same
weights on the same machine, software and thread count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from arforcing.data.actions import step_actions, unnormalize_xy
from arforcing.data.format import Trajectory
from arforcing.data.images import load_frames
from arforcing.data.registry import DatasetSpec
from arforcing.metrics.pixel import dequantize, quantize


@dataclass(frozen=True)
class IDMConfig:
    image_size: int = 32
    channels: tuple[int, int] = (16, 32)  # encoder widths at 1/2 and 1/4 resolution; features: both, pooled
    head_channels: int = 64
    stride: int = 1  # frames between the two frames of a pair (1 = the dataset rate)


@dataclass(frozen=True)
class IDMTrainConfig:
    steps: int = 1000
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 50
    seed: int = 0
    max_pairs: int = 40000  # training pairs kept in memory (evenly spaced subset)
    still_fraction: float = 0.05  # share of each batch shown as a still pair: (frame, same frame) -> zero action


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1)


class FrameEncoder(nn.Module):
    """(B, 3, S, S) in [-1, 1] -> (B, C2, S/4, S/4) feature map; `pooled` -> (B, C1 + C2) embedding."""

    def __init__(self, channels: tuple[int, int]):
        super().__init__()
        c1, c2 = channels
        # a strided 4x4 first layer: cheaper on a CPU than full-resolution 3x3 layers (docs/evaluation.md, IDM)
        self.stem = nn.Sequential(nn.Conv2d(3, c1, 4, stride=2, padding=1), nn.ReLU())
        self.body = nn.Sequential(_conv(c1, c2), nn.ReLU(), _conv(c2, c2, 2), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(self.stem(x))

    def pooled(self, x: torch.Tensor) -> torch.Tensor:
        # The first layer's mean responses measure fine detail (edge energy), which the motion
        # features of the last layer mostly ignore: together they see blur (docs/evaluation.md).
        h1 = self.stem(x)
        return torch.cat([h1.mean(dim=(2, 3)), self.body(h1).mean(dim=(2, 3))], dim=1)


class InverseDynamicsNet(nn.Module):
    """`forward(prev, cur)` -> standardised step action (B, 3); `embed(frames)` -> (B, C1 + C2) features."""

    def __init__(self, cfg: IDMConfig):
        super().__init__()
        if cfg.image_size < 16 or cfg.image_size % 4:
            raise ValueError(f"IDM image_size must be a multiple of 4 and >= 16, got {cfg.image_size}")
        self.cfg = cfg
        c2, h = cfg.channels[1], cfg.head_channels
        self.encoder = FrameEncoder(cfg.channels)
        self.head = nn.Sequential(_conv(3 * c2, h, 2), nn.ReLU(), _conv(h, h, 2), nn.ReLU(), nn.AdaptiveAvgPool2d(2),
                                  nn.Flatten(), nn.Linear(4 * h, h), nn.ReLU(), nn.Linear(h, 3))

    @property
    def feature_dim(self) -> int:
        return sum(self.cfg.channels)

    def forward(self, prev: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        a, b = self.encoder(prev), self.encoder(cur)
        return self.head(torch.cat([a, b, b - a], dim=1))

    def embed(self, frames: torch.Tensor) -> torch.Tensor:
        return self.encoder.pooled(frames)


def init_weights(net: nn.Module, generator: torch.Generator) -> None:
    """Kaiming-uniform weights (PyTorch's default scale) drawn from `generator`, zero biases."""
    for module in net.modules():
        if isinstance(module, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_uniform_(module.weight, a=math.sqrt(5), generator=generator)
            nn.init.zeros_(module.bias)


def metric_step_actions(traj: Trajectory, spec: DatasetSpec, stride: int) -> np.ndarray:
    """(T - stride, 3) metric actions of every pair (i, i + stride) of a trajectory."""
    rows = []
    for start in range(stride):  # step_actions walks frames start, start + stride, ...
        if traj.n_frames - start > stride:
            rows.append((start, step_actions(traj.position[start:], traj.yaw[start:], spec, stride=stride)))
    out = np.zeros((traj.n_frames - stride, 3))
    for start, acts in rows:
        out[start::stride][: len(acts)] = acts
    return normalized_to_metric(out, spec)


def normalized_to_metric(actions: np.ndarray | torch.Tensor, spec: DatasetSpec) -> np.ndarray:
    """Normalised step actions (..., 3) of `spec`'s dataset -> metres and radians (float64 numpy)."""
    a = np.array(actions.detach().cpu().numpy() if isinstance(actions, torch.Tensor) else actions, dtype=np.float64)
    a[..., :2] = unnormalize_xy(a[..., :2], spec.action_min, spec.action_max) * spec.metric_waypoint_spacing
    return a


@dataclass
class PairSet:
    """Frames (uint8, one copy each) and the pairs (index of frame k-1, index of frame k, action)."""

    frames: torch.Tensor  # (F, 3, S, S) uint8
    first: torch.Tensor  # (P,) int64
    second: torch.Tensor  # (P,) int64
    actions: torch.Tensor  # (P, 3) float64 metres, radians

    def __len__(self) -> int:
        return len(self.first)


def build_pairs(trajs: list[tuple[Trajectory, DatasetSpec]], image_size: int, stride: int,
                max_pairs: int | None = None) -> PairSet:
    """Every consecutive pair at `stride` of the trajectories; above `max_pairs`, an evenly spaced subset."""
    index: list[tuple[int, int]] = []  # (trajectory number, frame i of the pair (i, i + stride))
    acts = []
    for t, (traj, spec) in enumerate(trajs):
        if traj.n_frames > stride:
            acts.append(metric_step_actions(traj, spec, stride))
            index += [(t, i) for i in range(traj.n_frames - stride)]
    if not index:
        raise ValueError(f"no frame pairs at stride {stride}: the trajectories are too short")
    actions = np.concatenate(acts)
    keep = np.arange(len(index))
    if max_pairs is not None and len(index) > max_pairs:
        keep = np.unique(np.linspace(0, len(index) - 1, max_pairs).round().astype(np.int64))
    needed = sorted({(index[k][0], index[k][1] + d) for k in keep for d in (0, stride)})
    slot = {key: n for n, key in enumerate(needed)}
    chunks = []
    for start in range(0, len(needed), 512):  # decode in chunks: bounded float memory
        part = needed[start : start + 512]
        chunks.append(quantize(load_frames([trajs[t][0].frame_path(i) for t, i in part], image_size)))
    first = torch.tensor([slot[(index[k][0], index[k][1])] for k in keep], dtype=torch.int64)
    second = torch.tensor([slot[(index[k][0], index[k][1] + stride)] for k in keep], dtype=torch.int64)
    return PairSet(torch.cat(chunks), first, second, torch.from_numpy(actions[keep]))


def mirrored(actions: torch.Tensor) -> torch.Tensor:
    """The actions of the left-right mirrored world: dy and dyaw change sign."""
    return actions * torch.tensor([1.0, -1.0, -1.0], dtype=actions.dtype)


def action_stats(actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard deviation (3,) over the actions and their mirror images (float64)."""
    both = torch.cat([actions, mirrored(actions)]).double()
    std = both.std(dim=0)
    if (std <= 0).any():
        raise ValueError(f"IDM training actions have zero spread in a component (std {std.tolist()}); "
                         "the trajectories do not move")
    return both.mean(dim=0), std


def _lr_at(step: int, cfg: IDMTrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * progress))


def train_idm(pairs: PairSet, cfg: IDMConfig, train: IDMTrainConfig, log=None) -> tuple[InverseDynamicsNet, dict]:
    """Train an IDM on `pairs`; returns the network (eval mode) and a record of the run."""
    gen = torch.Generator().manual_seed(train.seed)
    net = InverseDynamicsNet(cfg)
    init_weights(net, gen)
    mean, std = action_stats(pairs.actions)
    target = ((pairs.actions.double() - mean) / std).float()
    target_mirror = ((mirrored(pairs.actions).double() - mean) / std).float()
    still = ((torch.zeros(3, dtype=torch.float64) - mean) / std).float()
    opt = torch.optim.AdamW(net.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    order, cursor, losses = torch.randperm(len(pairs), generator=gen), 0, []
    net.train()
    for step in range(train.steps):
        if cursor + train.batch_size > len(order):
            order, cursor = torch.randperm(len(pairs), generator=gen), 0
        idx = order[cursor : cursor + train.batch_size]
        cursor += train.batch_size
        flip = torch.rand(len(idx), generator=gen) < 0.5
        prev, cur = dequantize(pairs.frames[pairs.first[idx]]), dequantize(pairs.frames[pairs.second[idx]])
        prev = torch.where(flip[:, None, None, None], prev.flip(-1), prev)
        cur = torch.where(flip[:, None, None, None], cur.flip(-1), cur)
        y = torch.where(flip[:, None], target_mirror[idx], target[idx])
        n_still = int(round(train.still_fraction * len(idx)))  # idx is shuffled: the first ones are random
        cur = torch.cat([prev[:n_still], cur[n_still:]])
        y = torch.cat([still.expand(n_still, 3), y[n_still:]])
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, train)
        loss = F.l1_loss(net(prev, cur), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if log is not None and (step + 1) % max(1, train.steps // 10) == 0:
            log(f"IDM step {step + 1}/{train.steps}: L1 (std units) {np.mean(losses[-50:]):.4f}")
    net.eval()
    record = {"n_pairs": len(pairs), "n_frames": int(len(pairs.frames)),
              "final_train_l1": float(np.mean(losses[-50:])) if losses else None}
    return net, {"action_mean": mean.tolist(), "action_std": std.tolist(), **record}


__all__ = ["IDMConfig", "IDMTrainConfig", "InverseDynamicsNet", "PairSet", "action_stats", "build_pairs",
           "init_weights", "metric_step_actions", "normalized_to_metric", "train_idm"]
