"""Exponential moving average of the model's parameters.

The EMA is a full copy of the (unwrapped) model, sharded exactly like it under FSDP2, so the
update is a local element-wise lerp per shard and checkpointing it uses the same state-dict code
as the model. It is kept in float32 whatever the training precision.
"""

from __future__ import annotations

import copy

import torch


class EMA:
    """`ema = decay * ema + (1 - decay) * model`, optionally with a warm-up of the decay.

    With `warmup`, update n (0-based) uses min(decay, (1 + n) / (10 + n)): early averages forget
    the random initialisation quickly, which matters for short CPU runs; large runs converge to
    `decay` after ~10 / (1 - decay) updates.
    """

    def __init__(self, model: torch.nn.Module, decay: float, warmup: bool = False):
        self.module = copy.deepcopy(model).eval()
        self.module.requires_grad_(False)
        self.decay = float(decay)
        self.warmup = bool(warmup)
        self.num_updates = 0

    def current_decay(self) -> float:
        if not self.warmup:
            return self.decay
        n = self.num_updates
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        decay = self.current_decay()
        ema_params = list(self.module.parameters())
        params = list(model.parameters())
        if len(ema_params) != len(params):
            raise ValueError(f"EMA holds {len(ema_params)} parameters, the model {len(params)}")
        # lerp(ema, p, 1 - decay) = ema + (1 - decay) * (p - ema)
        torch._foreach_lerp_(ema_params, [p.detach() for p in params], 1.0 - decay)
        self.num_updates += 1

    @torch.no_grad()
    def copy_from(self, model: torch.nn.Module) -> None:
        for e, p in zip(self.module.parameters(), model.parameters()):
            e.copy_(p)
