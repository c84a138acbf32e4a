"""Named policy sizes: the published GNM and NoMaD, and CPU sizes that train in minutes.

`POLICY_SIZES[name]()` returns a fresh config; `build_policy(config, seed)` the module;
`policy_config_from_dict` reads a config back from `config.json` (unknown keys are an error).

CPU sizes keep the published structure (module names, heads, loss, sampler) and shrink the
encoders (MobileNetV2 at width 0.5 with fewer blocks; EfficientNet-B0 scaled to width 0.25 and
depth 0.1, i.e. one block per stage, with GroupNorm over 8 channels so narrow layers keep several
groups, and a stride-2 first stage so its five encoder passes per sample run at a quarter of the
pixels), the embeddings and the UNet. They read 64x48 frames (the embedded world's size) and
predict L = 8 steps (the 2 s planning horizon at 4 Hz; the published GNM predicts only 5).
Training cost per step: `benchmarks/policy_steps.py` (docs/policies.md has the numbers).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import torch

from arforcing.policies.gnm import GNM, GNMConfig
from arforcing.policies.nomad import NoMaD, NoMaDConfig

PolicyConfig = GNMConfig | NoMaDConfig

# MobileNetV2 stages with fewer repeats (t, c, n, s) for the CPU GNM
_SHORT_STAGES = [[1, 16, 1, 1], [6, 24, 1, 2], [6, 32, 2, 2], [6, 64, 2, 2], [6, 96, 1, 1], [6, 160, 1, 2]]


def _gnm_cpu() -> GNMConfig:
    return GNMConfig(len_traj_pred=8, obs_encoding_size=128, goal_encoding_size=128, goal_hidden=128,
                     mlp_dims=[128, 32], width_mult=0.5, last_channel=256, stages=[list(s) for s in _SHORT_STAGES],
                     image_width=64, image_height=48)


def _gnm_tiny() -> GNMConfig:
    """For tests: a few thousand parameters."""
    return GNMConfig(context_size=2, len_traj_pred=4, obs_encoding_size=16, goal_encoding_size=16, goal_hidden=16,
                     mlp_dims=[16, 8], width_mult=0.25, last_channel=32, stages=[[1, 16, 1, 2], [2, 24, 1, 2]],
                     image_width=32, image_height=24)


def _nomad_cpu() -> NoMaDConfig:
    return NoMaDConfig(encoding_size=96, attn_heads=4, attn_layers=2, down_dims=[16, 32, 64],
                       diffusion_step_embed_dim=32, width_coefficient=0.25, depth_coefficient=0.1,
                       depth_divisor=8, norm_group_channels=8, include_top=False, first_stage_stride=2,
                       image_width=64, image_height=48)


def _nomad_tiny() -> NoMaDConfig:
    """For tests."""
    return NoMaDConfig(context_size=2, len_traj_pred=4, encoding_size=32, attn_heads=2, attn_layers=1,
                       down_dims=[16, 32], diffusion_step_embed_dim=16, diffusion_steps=5, width_coefficient=0.25,
                       depth_coefficient=0.1, depth_divisor=8, norm_group_channels=8, include_top=False,
                       image_width=32, image_height=32)


POLICY_SIZES: dict[str, Callable[[], PolicyConfig]] = {
    "gnm": GNMConfig,  # published: 8,663,797 parameters
    "gnm-cpu": _gnm_cpu,
    "gnm-tiny": _gnm_tiny,
    "nomad": NoMaDConfig,  # published: 19,049,675 parameters
    "nomad-cpu": _nomad_cpu,
    "nomad-tiny": _nomad_tiny,
}

_CLASSES = {"gnm": (GNMConfig, GNM), "nomad": (NoMaDConfig, NoMaD)}


def get_policy_config(size: str, **overrides) -> PolicyConfig:
    """The config of a named size with fields replaced by `overrides` (unknown fields are an error)."""
    if size not in POLICY_SIZES:
        raise ValueError(f"unknown policy size {size!r}; expected one of {', '.join(POLICY_SIZES)}")
    config = POLICY_SIZES[size]()
    names = {f.name for f in dataclasses.fields(config)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ValueError(f"policy size {size!r}: unknown field(s) {bad}; valid: {', '.join(sorted(names))}")
    return dataclasses.replace(config, **overrides)


def policy_config_from_dict(data: dict, source: str = "<dict>") -> PolicyConfig:
    """Inverse of `config.to_dict()`: {"kind": "gnm" | "nomad", field: value, ...}."""
    data = dict(data)
    kind = data.pop("kind", None)
    if kind not in _CLASSES:
        raise ValueError(f"{source}: policy kind {kind!r}; expected one of {', '.join(_CLASSES)}")
    cls = _CLASSES[kind][0]
    names = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(data) - names)
    if bad:
        raise ValueError(f"{source}: unknown {kind} config field(s) {bad}")
    return cls(**data)


def build_policy(config: PolicyConfig, seed: int = 0) -> GNM | NoMaD:
    """The module of `config`, initialised from `seed` (the global RNG is left as it was)."""
    cls = _CLASSES[config.kind][1]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return cls(config)


def count_parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
