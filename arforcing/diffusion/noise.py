"""Gaussian draws with an explicit generator (or the caller's global stream when none is given)."""

from __future__ import annotations

from typing import Sequence, Union

import torch

GeneratorLike = Union[torch.Generator, Sequence[torch.Generator], None]


def randn_like(x: torch.Tensor, generator: GeneratorLike = None) -> torch.Tensor:
    """Standard normal noise shaped like `x` (same dtype and device).

    generator:
      - None: `torch.randn_like(x)`, i.e. the global stream, so code that seeds
        `torch.manual_seed` (the NWM reference loops) is reproduced draw for draw;
      - a torch.Generator: drawn on the generator's device and moved to x's device, so a CPU
        generator gives the same numbers whether x lives on CPU or GPU;
      - a list of B generators: sample i is drawn from generator[i] alone, so a sample's noise
        does not depend on the rest of the batch (batch-invariant sampling).
    """
    if generator is None:
        return torch.randn_like(x)
    if isinstance(generator, torch.Generator):
        return torch.randn(x.shape, generator=generator, device=generator.device, dtype=x.dtype).to(x.device)
    gens = list(generator)
    if len(gens) != x.shape[0]:
        raise ValueError(f"randn_like: got {len(gens)} generators for a batch of {x.shape[0]}")
    return torch.cat([randn_like(x[i : i + 1], g) for i, g in enumerate(gens)], dim=0)
