"""The configuration of a policy training run: typed sections, YAML files, `section.field=value` overrides.

    policy:     size (a registry name) and fields (overrides of that size's architecture)
    data:       root, datasets, split, splits, max_dist, negative_mining, cache_frames, num_workers
    loss:       alpha, min_action / max_action (< 0: the published value of the kind), goal_mask_prob
    optim:      optimizer (adam | adamw), lr, betas, weight_decay, schedule (constant | cosine),
                warmup_steps, grad_clip (0: off)
    ema:        decay, warmup
    train:      seed, batch_size, max_steps, device (auto | cpu | cuda), num_threads
    checkpoint: every, keep_every
    log:        tensorboard, progress

An unknown section or field or a value of the wrong type raises `ConfigError` naming it.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from arforcing.config import ConfigError, parse_override, set_field

# the published loss settings per kind: alpha, (min_action, max_action)
PUBLISHED_LOSS = {"gnm": (0.5, (2, 10)), "nomad": (1e-4, (3, 20))}


@dataclass
class PolicySection:
    size: str = "gnm-cpu"
    fields: dict = field(default_factory=dict)


@dataclass
class PolicyDataConfig:
    root: str = "data"
    datasets: list[str] = field(default_factory=lambda: ["recon"])
    split: str = "train"
    splits: str = ""  # "" = ROOT/data_splits
    max_dist: int = 20  # goal offsets 0..max_dist frames; negatives are labelled max_dist
    negative_mining: bool = True
    cache_frames: int = 50_000  # decoded frames kept per process
    num_workers: int = 0


@dataclass
class PolicyLossConfig:
    alpha: float = -1.0  # < 0: GNM 0.5 (0.5e-2 dist + 0.5 action), NoMaD 1e-4 (dist vs noise)
    min_action: int = -1  # actions are supervised for min_action < d < max_action (< 0: published)
    max_action: int = -1
    goal_mask_prob: float = 0.5  # NoMaD: probability of hiding the goal


@dataclass
class PolicyOptimConfig:
    optimizer: str = "adam"
    lr: float = 7e-4
    betas: list[float] = field(default_factory=lambda: [0.9, 0.98])
    weight_decay: float = 0.0
    schedule: str = "constant"
    warmup_steps: int = 0
    grad_clip: float = 0.0


@dataclass
class PolicyEMAConfig:
    decay: float = 0.999
    warmup: bool = True


@dataclass
class PolicyTrainSection:
    seed: int = 0
    batch_size: int = 32
    max_steps: int = 3000
    device: str = "auto"
    num_threads: int = 0


@dataclass
class PolicyCheckpointConfig:
    every: int = 500
    keep_every: int = 0


@dataclass
class PolicyLogConfig:
    tensorboard: bool = False
    progress: bool = True


@dataclass
class PolicyTrainConfig:
    policy: PolicySection = field(default_factory=PolicySection)
    data: PolicyDataConfig = field(default_factory=PolicyDataConfig)
    loss: PolicyLossConfig = field(default_factory=PolicyLossConfig)
    optim: PolicyOptimConfig = field(default_factory=PolicyOptimConfig)
    ema: PolicyEMAConfig = field(default_factory=PolicyEMAConfig)
    train: PolicyTrainSection = field(default_factory=PolicyTrainSection)
    checkpoint: PolicyCheckpointConfig = field(default_factory=PolicyCheckpointConfig)
    log: PolicyLogConfig = field(default_factory=PolicyLogConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_CHOICES = {("optim", "optimizer"): ("adam", "adamw"), ("optim", "schedule"): ("constant", "cosine"),
            ("train", "device"): ("auto", "cpu", "cuda")}


def _set(cfg: PolicyTrainConfig, section: str, key: str, value: Any, source: str) -> None:
    sections = typing.get_type_hints(PolicyTrainConfig)
    if section not in sections:
        raise ConfigError(f"{source}: unknown section {section!r}; valid: {', '.join(sections)}")
    set_field(getattr(cfg, section), section, key, value, source, choices=_CHOICES)


def policy_train_config_from_dict(data: dict, source: str = "<dict>", cfg: PolicyTrainConfig | None = None,
                                  *, validate: bool = True) -> PolicyTrainConfig:
    cfg = cfg or PolicyTrainConfig()
    for section, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: section {section!r} must be a mapping, got {values!r}")
        for key, value in values.items():
            _set(cfg, section, key, value, source)
    if validate:
        validate_policy_train_config(cfg, source)
    return cfg


def validate_policy_train_config(cfg: PolicyTrainConfig, source: str) -> None:
    """Values the types allow but a run cannot use (ConfigError naming the field), checked before anything
    is written."""
    from arforcing.utils.paths import PathEscapeError, check_component

    def fail(key: str, value: Any, want: str) -> None:
        raise ConfigError(f"{source}: {key} = {value!r}: expected {want}")

    for key, value in (("train.batch_size", cfg.train.batch_size), ("train.max_steps", cfg.train.max_steps),
                       ("checkpoint.every", cfg.checkpoint.every), ("data.max_dist", cfg.data.max_dist)):
        if value < 1:
            fail(key, value, "a positive integer")
    for key, value in (("checkpoint.keep_every", cfg.checkpoint.keep_every), ("data.cache_frames", cfg.data.cache_frames),
                       ("data.num_workers", cfg.data.num_workers), ("train.num_threads", cfg.train.num_threads),
                       ("optim.warmup_steps", cfg.optim.warmup_steps)):
        if value < 0:
            fail(key, value, "an integer >= 0")
    o = cfg.optim
    if not 0 < o.lr < float("inf"):
        fail("optim.lr", o.lr, "a finite number > 0")
    for key, value in (("optim.weight_decay", o.weight_decay), ("optim.grad_clip", o.grad_clip)):
        if not 0 <= value < float("inf"):
            fail(key, value, "a finite number >= 0")
    if len(o.betas) != 2 or not all(0.0 <= b < 1.0 for b in o.betas):
        fail("optim.betas", o.betas, "two values in [0, 1)")
    if not 0.0 <= cfg.ema.decay <= 1.0:
        fail("ema.decay", cfg.ema.decay, "a value in [0, 1]")
    if not 0.0 <= cfg.loss.goal_mask_prob <= 1.0:
        fail("loss.goal_mask_prob", cfg.loss.goal_mask_prob, "a probability in [0, 1]")
    if not cfg.data.datasets:
        fail("data.datasets", cfg.data.datasets, "at least one dataset under data.root")
    for name in cfg.data.datasets:
        try:
            check_component(name, "dataset name")
        except PathEscapeError as err:
            raise ConfigError(f"{source}: data.datasets: {err}") from None


def load_policy_train_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> PolicyTrainConfig:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"policy config not found: {path}")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a YAML mapping of sections")
    cfg = policy_train_config_from_dict(data, str(path), validate=False)  # validated with the overrides
    for text in overrides:
        section, key, value = parse_override(text)
        _set(cfg, section, key, value, f"override {text!r}")
    validate_policy_train_config(cfg, str(path) + (" with overrides" if overrides else ""))
    return cfg


def dump_policy_train_config(cfg: PolicyTrainConfig) -> str:
    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)
