"""The objective plug-in: an `Objective` turns one micro-batch into gradients.

The trainer owns everything else (data, optimizer, EMA, checkpoints, distribution); an objective
only decides *what is supervised and with which context*. It performs its own backward pass(es)
through `StepContext.backward`, so a schedule may call backward once (parallel), once per
autoregressive step (AR Forcing: peak memory independent of L) or alternate generator and critic
updates (a schedule with a critic keeps it and its optimizer in `state_dict`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import torch

from arforcing.config import ConfigError, ObjectiveConfig, register_objective_config

Metrics = dict[str, torch.Tensor]


@dataclass
class StepContext:
    """What the trainer lends an objective for one micro-batch.

    generator: per-rank stream (diffusion t and noise), on the training device.
    shared_generator: CPU stream seeded identically on every rank: every draw that decides control
        flow (how many forwards run) comes from it, so collective ops (FSDP all-gathers) line up.
    loss_scale: multiplies every backward (1 / grad_accum).
    autocast_dtype: bf16 on CUDA, None for fp32.
    grad_sync: `grad_sync(enabled)` -> context manager wrapping a forward+backward; disabled means
        gradients accumulate locally (DDP no_sync / FSDP2 requires_gradient_sync(False)).
    last_micro: whether this micro-batch is the last of the optimizer step (gradients sync then).
    tokenizer: for pixel round trips (decode -> clip -> encode).
    visuals: None, or (on the steps the trainer logs images, `log.image_every`) a dict the
        objective fills through `add_visual` with the frames it would let a user see: one row per
        name, one column per call (e.g. per autoregressive step), the first item of the batch.
    """

    generator: torch.Generator
    shared_generator: torch.Generator
    loss_scale: float = 1.0
    autocast_dtype: torch.dtype | None = None
    grad_sync: Callable[[bool], AbstractContextManager] = field(default=lambda enabled: nullcontext())
    last_micro: bool = True
    tokenizer: Any = None
    visuals: dict[str, list[torch.Tensor]] | None = None

    def add_visual(self, name: str, frames: torch.Tensor) -> None:
        """Append the first item of `frames` (B, C, H, W latents) to row `name` of the image log."""
        if self.visuals is not None:
            self.visuals.setdefault(name, []).append(frames[0].detach().float().cpu())

    @property
    def device(self) -> torch.device:
        return self.generator.device

    def autocast(self) -> AbstractContextManager:
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.autocast_dtype)

    def micro_step(self, final: bool) -> AbstractContextManager:
        """Wrap one forward+backward; `final` marks the objective's last backward of the micro-batch."""
        return self.grad_sync(final and self.last_micro)

    def backward(self, loss: torch.Tensor) -> None:
        (loss * self.loss_scale).backward()

    def randint(self, high: int, n: int, low: int = 0) -> torch.Tensor:
        return torch.randint(low, high, (n,), generator=self.generator, device=self.device)

    def randn(self, shape: tuple[int, ...] | torch.Size) -> torch.Tensor:
        return torch.randn(tuple(shape), generator=self.generator, device=self.device)


@dataclass(frozen=True)
class ForwardCount:
    """Model forwards per optimizer micro-batch, in frames (one forward of one frame = 1).

    grad: forwards whose graph is backpropagated; no_grad: the extra ones (context sources,
    teacher and critic scores) that cost compute but no backward; frames: the target frames the
    micro-batch trains on (None: one per gradient forward, as in parallel and AR Forcing).
    """

    grad: float
    no_grad: float = 0.0
    frames: float | None = None

    @property
    def supervised(self) -> float:
        return self.grad if self.frames is None else self.frames

    @property
    def total(self) -> float:
        return self.grad + self.no_grad


class Objective(ABC):
    """A training schedule, self-described: its config, its samples, its horizon, its cost.

    A subclass sets `name` and `Config` (a dataclass deriving from `ObjectiveConfig` holding every
    setting of the schedule: the config section `objective` is parsed with it), and implements
    `build_samples` (the dataset layout its `step` consumes) and `step`. Registering it with
    `@register_objective` is all the rest of the toolkit needs: training, checkpoints, resume,
    evaluation and the demo reach a schedule only through these methods.
    """

    name: ClassVar[str]
    Config: ClassVar[type[ObjectiveConfig]] = ObjectiveConfig

    def __init__(self, cfg: ObjectiveConfig):
        self.cfg = cfg

    @classmethod
    def build_samples(cls, cfg: Any, source: Any, spec: Any, names: list[str], common: dict[str, Any]):
        """The training dataset of one dataset's trajectories `names` (a map-style Dataset).

        cfg: the whole `Config`; source: a FrameSource; spec: the DatasetSpec; common: context_size,
        traj_stride, seed, skip_short as the trainer's config sets them.
        """
        raise NotImplementedError(f"objective {cls.name!r} does not say which samples it trains on")

    @classmethod
    def horizon(cls, cfg: ObjectiveConfig) -> int:
        """The longest run of self-generated context frames trained on (1: ground-truth context only)."""
        return 1

    @classmethod
    def forward_passes(cls, cfg: Any) -> ForwardCount:
        """Model forwards per micro-batch of `cfg.train.batch_size` items (compute accounting)."""
        raise NotImplementedError(f"objective {cls.name!r} does not count its forwards")

    def setup(self, model: torch.nn.Module, diffusion: Any, device: torch.device, config: Any) -> None:
        """Called once by the trainer after the model is placed, before a resume restores state.

        An objective with networks of its own (a critic, a frozen teacher) builds them here; `config`
        is the run's whole `Config` (e.g. `config.init` names the pretrained weights a teacher is
        rebuilt from, also on resume, when `model` already holds the trained weights)."""

    @abstractmethod
    def step(self, model: torch.nn.Module, diffusion: Any, batch: dict, ctx: StepContext) -> Metrics:
        """Run forwards and backwards for one micro-batch; return detached scalar metrics.

        Must include `loss`, `frames` (supervised target frames) and `samples` (batch items).
        """

    def state_dict(self) -> dict[str, Any]:
        """Objective-owned training state (a critic, its optimizer); checkpointed with the run."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            raise ValueError(f"objective {self.name!r} holds no state but the checkpoint has {sorted(state)}")


OBJECTIVES: dict[str, type[Objective]] = {}


def register_objective(cls: type[Objective]) -> type[Objective]:
    """Make `cls` selectable as `objective.name = cls.name` (its `Config` parses the section)."""
    if not (isinstance(cls.Config, type) and issubclass(cls.Config, ObjectiveConfig)):
        raise TypeError(f"objective {cls.__name__}: Config must be a dataclass deriving from ObjectiveConfig")
    register_objective_config(cls.name, cls.Config)
    OBJECTIVES[cls.name] = cls
    return cls


def objective_class(name: str) -> type[Objective]:
    if name not in OBJECTIVES:
        raise ValueError(f"objective.name = {name!r}: expected one of {', '.join(sorted(OBJECTIVES))}")
    return OBJECTIVES[name]


def build_objective(cfg: ObjectiveConfig, **kwargs: Any) -> Objective:
    cls = objective_class(cfg.name)
    if not isinstance(cfg, cls.Config):
        raise TypeError(f"objective {cfg.name!r} needs its own config ({cls.Config.__name__}), got "
                        f"{type(cfg).__name__}; build it with arforcing.config (objective.name selects it)")
    return cls(cfg, **kwargs)


def checked_chain(section: ObjectiveConfig, key: str, diffusion_steps: int) -> list[int]:
    """The model timesteps (first to last) of the chain named by `objective.<key>`, or a ConfigError naming it."""
    from arforcing.diffusion.respace import chain_timesteps

    try:
        steps = chain_timesteps(diffusion_steps, getattr(section, key))
    except ValueError as err:
        raise ConfigError(f"objective.{key} = {getattr(section, key)!r}: {err}") from None
    if len(steps) < 2:  # what a respaced diffusion refuses later, said here with the field's name
        raise ConfigError(f"objective.{key} = {getattr(section, key)!r} has {len(steps)} step(s); a chain needs >= 2")
    return steps


def refuse_fsdp(section: ObjectiveConfig, cfg, networks: str) -> None:
    """Schedules with networks of their own (a teacher, a critic) that are not sharded run without FSDP."""
    if cfg.train.distributed == "fsdp":
        raise ConfigError(f"train.distributed = fsdp: objective.name = {section.name} supports none or ddp "
                          f"({networks} not sharded)")


def copy_with_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], device) -> torch.nn.Module:
    """A copy of `model`'s architecture holding `weights` (a teacher or critic built from the init weights,
    while the model itself may already hold trained ones)."""
    import copy

    copied = copy.deepcopy(model)
    copied.load_state_dict(weights)
    return copied.to(device)


def loss_terms(out: dict) -> dict[str, torch.Tensor]:
    terms = {"loss": out["loss"].mean()}
    for key in ("mse", "vb"):
        if key in out:
            terms[key] = out[key].mean()
    return terms


