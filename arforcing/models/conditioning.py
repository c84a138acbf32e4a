"""What a CDiT prediction is conditioned on, embedded: `Conditioning`, and the checks of its inputs.

`CDiT.condition(x_cond, y, rel_t, ...)` checks its arguments once and embeds them; `CDiT.forward(x, t,
cond)` then adds only the timestep embedding. Nothing in a `Conditioning` depends on the diffusion
timestep, so a sampler builds one per generated frame and reuses it for every denoising step. (The
context keys/values are not in it: each block modulates the context with timestep-dependent
shift/scale before projecting it.)

It is a frozen dataclass of tensors: DDP moves it to the device like any input, torch.compile guards on
its tensors, and with FSDP2 `condition` runs under the root module's all-gather
(`training.distributed.shard_fsdp`), so gradients reach the embedders through it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Conditioning:
    """The embedded condition of one batch of target frames; build it with `CDiT.condition`.

    context_tokens: `(B, K*N, D)` patch + per-frame position (+ noise-level) embedding of the K
        context frames, LayerNorm-ed (the blocks' parameter-free `norm_cond`, applied once).
    frame_embedding: `(B, D)` `time_emb(rel_t) + action_emb(y)`, the part of the adaLN vector that is
        fixed for one target frame; the forward adds `t_emb(t)`.
    last_frame: `(B, C, H, W)` the frame an `x0_residual` CDiT adds its output to; None otherwise.
    """

    context_tokens: torch.Tensor
    frame_embedding: torch.Tensor
    last_frame: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        return self.frame_embedding.shape[0]


def _check_shape(name: str, value, expected: tuple, what: str) -> None:
    """ValueError naming `name` unless `value` is a tensor of shape `expected` (None entries: any size)."""
    shape = tuple(value.shape) if isinstance(value, torch.Tensor) else None
    if shape is None or len(shape) != len(expected) or any(e is not None and e != s for e, s in zip(expected, shape)):
        want = ", ".join("?" if e is None else str(e) for e in expected) + ("," if len(expected) == 1 else "")
        got = f"shape {shape}" if shape is not None else type(value).__name__
        raise ValueError(f"CDiT.condition: {name} ({what}) must have shape ({want}), got {got}")


def check_inputs(config, x_cond, y, rel_t, context_noise_level, last_frame, drop_action) -> None:
    """Raise a ValueError naming the first argument of `CDiT.condition` that does not fit a CDiT built
    with `config` (a `CDiTConfig`): its shape, or its presence where the model has no use for it."""
    k, c, s = config.context_size, config.in_channels, config.input_size
    _check_shape("x_cond", x_cond, (None, k, c, s, s), "context latents, oldest first")
    b = x_cond.shape[0]
    _check_shape("y", y, (b, 3), "the normalised action")
    _check_shape("rel_t", rel_t, (b,), "the target frame offset / 128")
    if context_noise_level is not None:
        if not config.context_noise_embed:
            raise ValueError("CDiT.condition: context_noise_level given, but this CDiT was built with "
                             "context_noise_embed=False")
        _check_shape("context_noise_level", context_noise_level, (b, k), "each context frame's noise level")
    if last_frame is not None:
        if not config.x0_residual:
            raise ValueError("CDiT.condition: last_frame given, but this CDiT was built with x0_residual=False")
        _check_shape("last_frame", last_frame, (b, c, s, s), "the frame the x0 residual is added to")
    if drop_action is not None:
        _check_shape("drop_action", drop_action, (b,), "True where the action is left out")
        if drop_action.dtype != torch.bool:
            raise ValueError(f"CDiT.condition: drop_action must be a bool tensor, got {drop_action.dtype}")


def check_forward(config, num_tokens: int, hidden_size: int, x, t, cond) -> None:
    """Raise a ValueError unless x `(B, C, H, W)`, t `(B,)` and cond (built for batch B by a CDiT of
    this config) fit together."""
    c, s = config.in_channels, config.input_size
    if not isinstance(cond, Conditioning):
        raise ValueError(f"CDiT.forward: cond must be the Conditioning of model.condition(...), got "
                         f"{type(cond).__name__}")
    if not isinstance(x, torch.Tensor) or tuple(x.shape) != (cond.batch, c, s, s):
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"CDiT.forward: x must have shape ({cond.batch}, {c}, {s}, {s}) (cond's batch), got {got}")
    if not isinstance(t, torch.Tensor) or tuple(t.shape) != (cond.batch,):
        got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"CDiT.forward: t must have shape ({cond.batch},), got {got}")
    if tuple(cond.context_tokens.shape[1:]) != (num_tokens, hidden_size) \
            or (cond.last_frame is not None) != config.x0_residual:
        raise ValueError("CDiT.forward: cond was built by a CDiT of another configuration "
                         f"(context tokens {tuple(cond.context_tokens.shape)}, last_frame "
                         f"{'given' if cond.last_frame is not None else 'None'}); build it with this model's condition")
