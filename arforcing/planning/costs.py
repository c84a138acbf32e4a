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
    uses_images = False  # True: prefer `goal_from_image` with the real goal frame
    source = "weight-free"  # what the cost's numbers come from (recorded in outputs)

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
    uses_images = True  # goals come from the real goal image when one is at hand (as NWM)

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
        source: str = "unspecified LPIPS network",
    ) -> None:
        self.network = network
        self.decode = decode
        self.batch_size = int(batch_size)
        self.source = source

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
            dist = self.network(pred_img, img.to(pred_img))
            out.append(dist.reshape(len(lat), -1).mean(dim=1).to(pred_latent.device, torch.float32))
        return torch.cat(out)


COST_NAMES = ("lpips", "latent")


def check_cost_available(name: str, alexnet_weights: str | None = None) -> None:
    """Fail fast (before checkpoints or data are loaded) when `name` cannot be built here."""
    if name not in COST_NAMES:
        raise ValueError(f"unknown planning cost {name!r}; expected one of {', '.join(COST_NAMES)}")
    if name == "lpips":
        from arforcing.metrics.perceptual import ALEXNET_FILE, MetricUnavailable, resolve_weights_file

        try:
            resolve_weights_file(alexnet_weights, ALEXNET_FILE, "LPIPS AlexNet", "--alexnet-weights")
        except MetricUnavailable as err:
            raise CostUnavailableError(_unavailable(err)) from err


def _unavailable(err: Exception) -> str:
    return f"the LPIPS planning cost is unavailable: {err}; or plan with the weight-free latent distance: --cost latent"


def build_cost(
    name: str,
    *,
    decode: Callable[[torch.Tensor], torch.Tensor] | None = None,
    alexnet_weights: str | None = None,
    device: str | torch.device = "cpu",
    lpips_module: torch.nn.Module | None = None,
    batch_size: int = 64,
) -> PlanningCost:
    """The cost `name` ("lpips" | "latent"). LPIPS needs the tokenizer's `decode` and the AlexNet
    trunk weights (offline: `alexnet_weights` or the torch hub cache, see arforcing.metrics);
    without them this raises `CostUnavailableError` saying how to provide them or to use `latent`.
    `lpips_module` injects a stand-in network (tests)."""
    if name == "latent":
        return LatentMSECost()
    if name != "lpips":
        raise ValueError(f"unknown planning cost {name!r}; expected one of {', '.join(COST_NAMES)}")
    if decode is None:
        raise ValueError("the lpips cost needs the tokenizer's decode to turn predicted latents into images")
    from arforcing.metrics.perceptual import ALEXNET_FILE, LPIPSMetric, MetricUnavailable, resolve_weights_file

    if lpips_module is not None:
        metric, source = LPIPSMetric(lpips_module, device), "stand-in module (not real LPIPS)"
    else:
        try:
            path = resolve_weights_file(alexnet_weights, ALEXNET_FILE, "LPIPS AlexNet", "--alexnet-weights")
        except MetricUnavailable as err:
            raise CostUnavailableError(_unavailable(err)) from err
        metric, source = LPIPSMetric.from_alexnet_file(path, device), f"lpips v0.1 alex, trunk {path}"
    return LPIPSCost(metric, decode, batch_size, source)
