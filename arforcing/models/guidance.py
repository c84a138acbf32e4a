"""Classifier-free guidance on the action: a sampling-time wrapper around a CDiT.

    guided = ActionGuidance(model, scale=2.0)     # model trained with action_dropout > 0
    out = guided(x, t, guided.condition(x_cond, y, rel_t))

computes the prediction with the action and without it (the action embedding zeroed, as action
dropout trains it) in one batch of 2B and returns `uncond + scale * (cond - uncond)` on the
prediction channels (the variance channels of a learn_sigma model are the conditional ones).
scale 1 is the conditional prediction. This is not part of NWM: it is a lever for models whose
frames respond too weakly to their actions. Its `condition` embeds both halves once, like the CDiT's,
so rollouts and planning reuse them across the denoising steps of a frame.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from arforcing.models.conditioning import Conditioning


class ActionGuidance(nn.Module):
    def __init__(self, model: nn.Module, scale: float):
        super().__init__()
        if not scale >= 0 or scale == float("inf"):
            raise ValueError(f"action guidance scale must be a finite number >= 0, got {scale}")
        self.module, self.scale = model, float(scale)

    def condition(self, x_cond: torch.Tensor, y: torch.Tensor, rel_t: torch.Tensor, *,
                  context_noise_level: torch.Tensor | None = None,
                  last_frame: torch.Tensor | None = None) -> Conditioning:
        """The wrapped model's conditioning of batch 2B: rows [0, B) with the action, [B, 2B) without."""
        kwargs = dict(context_noise_level=context_noise_level, last_frame=last_frame)
        c = self.module.condition(x_cond, y, rel_t, **kwargs)
        u = self.module.condition(x_cond, y, rel_t, drop_action=torch.ones(y.shape[0], dtype=torch.bool), **kwargs)
        return Conditioning(context_tokens=torch.cat([c.context_tokens, u.context_tokens]),
                            frame_embedding=torch.cat([c.frame_embedding, u.frame_embedding]),
                            last_frame=None if c.last_frame is None else torch.cat([c.last_frame, u.last_frame]))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        out_c, out_u = self.module(torch.cat([x, x]), torch.cat([t, t]), cond).chunk(2)
        c = self.module.in_channels
        guided = out_u[:, :c] + self.scale * (out_c[:, :c] - out_u[:, :c])
        return torch.cat([guided, out_c[:, c:]], dim=1)
