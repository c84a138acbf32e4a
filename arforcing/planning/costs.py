"""Terminal planning costs d(x_T, x_goal) (paper Eq. planning_objective).

A cost compares the final predicted latent of each candidate with the goal and returns one
number per candidate (lower is better). Goals are prepared once per planning sample
(`goal_from_latent` / `goal_from_image`), then gathered to the candidate batch.

* `LPIPSCost`: the paper's cost, LPIPS between the decoded final frame and the goal image
  (NWM: `lpips.LPIPS(net='alex')` on images in [-1, 1]). Needs the LPIPS network's weights.
* `LatentMSECost`: weight-free alternative, mean squared distance in latent space.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable

import torch


class CostUnavailableError(ValueError):
    """A cost cannot be built here (e.g. LPIPS weights are not available offline)."""


class PlanningCost(ABC):
    """Per-candidate terminal cost; see module doc."""

    name: str

    @abstractmethod
    def goal_from_latent(self, latent: torch.Tensor) -> torch.Tensor:
        """Goal latents (S, C, h, w) -> the goal representation this cost compares against."""

    def goal_from_image(self, image: torch.Tensor) -> torch.Tensor:
        """Goal images (S, 3, H, W) in [-1, 1] -> goal representation (only costs that support it)."""
        raise NotImplementedError(f"cost {self.name!r} takes goals as latents")

    @abstractmethod
    def __call__(self, pred_latent: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """pred_latent (B, C, h, w), goal (B, ...) from goal_from_* -> cost (B,) float32."""


class LatentMSECost(PlanningCost):
    """Mean over (C, h, w) of the squared latent difference."""

    name = "latent"

    def goal_from_latent(self, latent: torch.Tensor) -> torch.Tensor:
        return latent

    def __call__(self, pred_latent: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        if pred_latent.shape != goal.shape:
            raise ValueError(f"latent cost: prediction {tuple(pred_latent.shape)} vs goal {tuple(goal.shape)}")
        return (pred_latent.float() - goal.float()).pow(2).flatten(1).mean(dim=1)


class LPIPSCost(PlanningCost):
    """LPIPS(decode(pred), goal image), batched in chunks of `batch_size` to bound memory.

    `network(a, b)` takes two image batches in [-1, 1] and returns per-pair distances of any shape
    with B leading elements (lpips.LPIPS returns (B, 1, 1, 1)). `decode` maps latents to images
    in [-1, 1] (a tokenizer's `decode`).
    """

    name = "lpips"

    def __init__(
        self,
        network: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        decode: Callable[[torch.Tensor], torch.Tensor],
        batch_size: int = 64,
    ) -> None:
        self.network = network
        self.decode = decode
        self.batch_size = int(batch_size)

    def _decode(self, latent: torch.Tensor) -> torch.Tensor:
        chunks = [self.decode(c).clamp(-1.0, 1.0) for c in latent.split(self.batch_size)]
        return torch.cat(chunks)

    def goal_from_latent(self, latent: torch.Tensor) -> torch.Tensor:
        return self._decode(latent)

    def goal_from_image(self, image: torch.Tensor) -> torch.Tensor:
        return image

    def __call__(self, pred_latent: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        out = []
        for lat, img in zip(pred_latent.split(self.batch_size), goal.split(self.batch_size)):
            pred_img = self._decode(lat)
            if pred_img.shape != img.shape:
                raise ValueError(f"lpips cost: decoded {tuple(pred_img.shape)} vs goal {tuple(img.shape)}")
            out.append(self.network(pred_img, img.to(pred_img)).reshape(len(lat), -1).mean(dim=1).float())
        return torch.cat(out)


COST_NAMES = ("lpips", "latent")
