"""The interface every planner offers: frames and goals in, the poses of the next steps out.

A planner (`Planner`) gets a `PlanningInput`: S `Observation`s planned together (each the true
frames seen so far and the goal frames), the horizon in steps and one `torch.Generator`. It returns
one `Plan` per observation: the poses of the next steps in the robot frame at the current time
(x forward, y left, in the dataset's spacing units; yaw in radians) and what the planner wants
recorded beside them. Open-loop (`evaluation.planning.evaluate_plan`) and closed-loop
(`evaluation.closed_loop.evaluate_closed_loop`) evaluation take any planner.

The planners: `cem.CEMPlanner` (CEM with a world model and a cost), `evaluation.policy_planning.
PolicyPlanner` (GNM / NoMaD alone) and `proposals.RankedProposals` (a proposer's candidates ranked
by a world model). `PlanningModel` is the world model as these planners see it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np
import torch
from PIL import Image

from arforcing.data.images import pil_to_model
from arforcing.planning.costs import PlanningCost


@dataclass
class PlanningModel:
    """A world model as planning sees it: latent-level `predict` (a `cem.Predictor`), its tokenizer
    and geometry. `identity` (checkpoint path, weights hash, sampler, ...) goes into the output JSON."""

    predict: object
    tokenizer: object
    image_size: int
    context_size: int
    latent_shape: tuple[int, int, int]
    device: torch.device
    identity: dict


class Observation:
    """One sample at one decision: the true frames so far and the goal frames, uint8 (H, W, 3).

    `goals` holds one goal per decision stride of the horizon (8 frames apart), the last being the
    final goal. `key` identifies the sample to a planner that reads per-sample data (a proposals
    file: its row), None where there is none. The world-model planners read latents through
    `latents` / `goal_latents`: here one posterior draw per call seeded by `seed`; the evaluations
    override them with their own documented seeding (see their JSON's `seeds`)."""

    def __init__(self, frames: Sequence[np.ndarray], goals: Sequence[np.ndarray], *, seed: int = 0, key=None):
        self._frames, self._goals, self.seed, self.key = list(frames), list(goals), seed, key

    def frames(self, n: int) -> list[np.ndarray]:
        """The last n true frames, oldest first; where fewer were seen the oldest repeats."""
        f = self._frames
        return [f[max(0, len(f) - n + i)] for i in range(n)]

    def goals(self, n: int | None = None) -> list[np.ndarray]:
        """The last n goal frames (all by default)."""
        return self._goals if n is None else self._goals[-n:]

    def images(self, n: int, size: int, device) -> torch.Tensor:
        """(n, 3, size, size) in [-1, 1]: the last n frames through the image pipeline."""
        return model_images(self.frames(n), size, device)

    def goal_images(self, n: int, size: int, device) -> torch.Tensor:
        """(n, 3, size, size): the last n goal frames through the image pipeline."""
        return model_images(self.goals(n), size, device)

    def latents(self, tokenizer, size: int, n: int, device) -> torch.Tensor:
        """(n, C, h, w): the last n frames encoded together."""
        return tokenizer.encode(self.images(n, size, device), generator=torch.Generator().manual_seed(self.seed))

    def goal_latents(self, tokenizer, size: int, n: int, device) -> torch.Tensor:
        """(n, C, h, w): the last n goal frames encoded together."""
        return tokenizer.encode(self.goal_images(n, size, device), generator=torch.Generator().manual_seed(self.seed))


def model_images(frames: list[np.ndarray], size: int, device) -> torch.Tensor:
    """uint8 (H, W, 3) frames -> (n, 3, size, size) in [-1, 1] through the image pipeline, on `device`."""
    return torch.stack([pil_to_model(Image.fromarray(f), size) for f in frames]).to(device)


def goal_representation(cost: PlanningCost, model: PlanningModel, obs: Observation, n: int) -> torch.Tensor:
    """The last n goals of `obs` prepared for `cost` (images or latents, as the cost compares them)."""
    if cost.uses_images:
        return cost.goal_from_image(obs.goal_images(n, model.image_size, model.device))
    return cost.goal_from_latent(obs.goal_latents(model.tokenizer, model.image_size, n, model.device))


@dataclass
class PlanningInput:
    """S observations planned together: they share `generator`, which drives every random draw.

    `extras`: the evaluation records the plans' extras; False (the closed loop) lets a planner
    skip work that only produces them."""

    observations: Sequence[Observation]
    horizon: int
    generator: torch.Generator
    extras: bool = True


@dataclass
class Candidates:
    """The alternatives a planner chose from: positions (M, H, 2), yaw (M, H), cost (M,) (lower wins)."""

    positions: np.ndarray
    yaw: np.ndarray
    cost: np.ndarray

    @property
    def ranking(self) -> list[int]:
        """Candidate indices from the lowest cost up (ties: the earlier candidate first)."""
        return np.argsort(self.cost, kind="stable").tolist()


@dataclass
class Plan:
    """The next `horizon` poses, positions (H, 2) float64 spacing units and yaw (H,) radians, in the
    robot frame at the current time; `candidates` if it chose among alternatives; `extras` are
    JSON-ready values the evaluation records with the sample (e.g. CEM's per-decision costs)."""

    positions: np.ndarray
    yaw: np.ndarray
    candidates: Candidates | None = None
    extras: dict = field(default_factory=dict)


class Planner(Protocol):
    """What the evaluations call. `mode` names the kind of planner (the JSON's `mode`); `identity`
    says what plans (the JSON's `model`); `context_size` is K, the true frames it needs up to the
    current one; `device` is where its generator lives; `cost` is the cost it minimises, if any."""

    mode: str
    identity: dict
    context_size: int
    device: torch.device = torch.device("cpu")
    cost: PlanningCost | None = None

    def settings(self) -> dict:
        """How it plans, recorded in the evaluation's config (CEM: param, cost, cem, prior)."""
        return {}

    def check_frames(self, width: int, height: int, source: str) -> None:
        """Refuse frames of `source` it cannot use (before any long work)."""

    def plan(self, inp: PlanningInput) -> list[Plan]:
        """One plan per observation of `inp`, each `inp.horizon` steps."""
        ...


class Proposer(Protocol):
    """A source of candidate paths for `proposals.RankedProposals` (a policy's samples, a file)."""

    identity: dict

    def propose(self, inp: PlanningInput, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per observation: positions (n, H, 2) and yaw (n, H) of n candidate paths, H = inp.horizon."""
        ...


def check_model_frames(model: PlanningModel, width: int, height: int, source: str) -> None:
    """A world model refuses frames smaller than its input (planning would upsample every frame)."""
    if width < model.image_size and height < model.image_size:
        raise ValueError(f"{source} frames are {width}x{height}, smaller than the checkpoint's "
                         f"{model.image_size}x{model.image_size} input: planning would upsample every frame")


def check_model_latents(model: PlanningModel) -> None:
    """The tokenizer's latents must be the model's input."""
    got = tuple(model.tokenizer.latent_shape(model.image_size))
    if got != tuple(model.latent_shape):
        raise ValueError(f"tokenizer latents {got} at {model.image_size} px do not match the checkpoint's "
                         f"input {tuple(model.latent_shape)}")


def rounded(x) -> list:
    """JSON-ready values rounded to 6 decimals (the evaluations' precision)."""
    return np.round(np.asarray(x, dtype=np.float64), 6).tolist()
