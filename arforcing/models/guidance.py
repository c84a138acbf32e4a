"""Classifier-free guidance on the action: a sampling-time wrapper around a CDiT.

    guided = ActionGuidance(model, scale=2.0)     # model trained with action_dropout > 0
    out = guided(x, t, y, x_cond=x_cond, rel_t=rel_t)

computes the prediction with the action and without it (the action embedding zeroed, as action
dropout trains it) in one batch of 2B and returns `uncond + scale * (cond - uncond)` on the
prediction channels (the variance channels of a learn_sigma model are the conditional ones).
scale 1 is the conditional prediction. This is not part of NWM: it is a lever for models whose
frames respond too weakly to their actions. The wrapper offers the same caching hooks as the CDiT
(`embed_context`, `embed_frame_condition`), so rollouts and planning reuse the context tokens and
the per-frame condition across denoising steps.
"""

from __future__ import annotations

import torch
import torch.nn as nn


class ActionGuidance(nn.Module):
    def __init__(self, model: nn.Module, scale: float):
        super().__init__()
        if not scale >= 0 or scale == float("inf"):
            raise ValueError(f"action guidance scale must be a finite number >= 0, got {scale}")
        self.module, self.scale = model, float(scale)

    def embed_context(self, x_cond: torch.Tensor, context_noise_level: torch.Tensor | None = None) -> torch.Tensor:
        return self.module.embed_context(x_cond, context_noise_level)

    def embed_frame_condition(self, y: torch.Tensor, rel_t: torch.Tensor) -> torch.Tensor:
        """`(B, 2D)`: the conditions with and without the action, side by side."""
        m = self.module
        return torch.cat([m.embed_frame_condition(y, rel_t), m.unconditional_frame_condition(rel_t)], dim=-1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, y: torch.Tensor | None = None,
                x_cond: torch.Tensor | None = None, rel_t: torch.Tensor | None = None, *,
                context_tokens: torch.Tensor | None = None, context_noise_level: torch.Tensor | None = None,
                last_frame: torch.Tensor | None = None, frame_condition: torch.Tensor | None = None) -> torch.Tensor:
        m, b = self.module, x.shape[0]
        if frame_condition is None:
            frame_condition = self.embed_frame_condition(y, rel_t)
        if context_tokens is None:
            if m.x0_residual and last_frame is None:
                last_frame = x_cond[:, -1]
            context_tokens = m.embed_context(x_cond, context_noise_level)
        cond, uncond = frame_condition.expand(b, -1).chunk(2, dim=-1)
        kwargs = {"context_tokens": torch.cat([context_tokens.expand(b, -1, -1)] * 2),
                  "frame_condition": torch.cat([cond, uncond])}
        if last_frame is not None:
            kwargs["last_frame"] = torch.cat([last_frame.expand(b, -1, -1, -1)] * 2)
        out_c, out_u = m(torch.cat([x, x]), torch.cat([t, t]), **kwargs).chunk(2)
        c = m.in_channels
        guided = out_u[:, :c] + self.scale * (out_c[:, :c] - out_u[:, :c])
        return torch.cat([guided, out_c[:, c:]], dim=1)
