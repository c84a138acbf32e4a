"""The Conditional Diffusion Transformer (CDiT) of Navigation World Models.

Computes the same function as NWM's `models.CDiT` and has the same state_dict (keys, shapes,
order), so NWM checkpoints load with `strict=True`:

    target tokens  = patch_embed(x) + pos_embed[K]                       (B, N, D)
    context tokens = patch_embed(x_cond[:, k]) + pos_embed[k], k < K      (B, K*N, D)
    c              = t_embedder(t) + time_embedder(rel_t) + y_embedder(y) (B, D)
    blocks: self-attention over target tokens, cross-attention target -> context, MLP,
            all adaLN-Zero modulated by c; context tokens are modulated but never updated
    out            = unpatchify(final_layer(tokens, c))                  (B, C_out, H, W)
    x0_residual:     out[:, :C] += x_cond[:, -1]  (x0 relative to the last context frame; ours)

Efficiency: the context embedding (patchify, position embedding and the parameter-free
LayerNorm every block applies to it) depends only on `x_cond`, so `embed_context` computes it
once per generated frame and `forward(..., context_tokens=...)` reuses it across all denoising
steps. The context keys/values are NOT cacheable: each block modulates the context with
timestep-dependent shift/scale before projecting it.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn as nn
import torch.nn.functional as F

from arforcing.models.embedders import ActionEmbedder, PatchEmbed, TimestepEmbedder
from arforcing.models.layers import CDiTBlock, FinalLayer


@dataclass(frozen=True)
class CDiTConfig:
    """Constructor arguments of `CDiT` (NWM's defaults; `context_noise_embed` and `x0_residual` are ours)."""

    input_size: int = 32
    context_size: int = 2
    patch_size: int = 2
    in_channels: int = 4
    hidden_size: int = 1152
    depth: int = 28
    num_heads: int = 16
    mlp_ratio: float = 4.0
    learn_sigma: bool = True
    context_noise_embed: bool = False
    x0_residual: bool = False
    action_scale: float = 1.0
    action_dropout: float = 0.0
    time_scale: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "model config") -> "CDiTConfig":
        """Validate and build; an unknown or ill-typed field is an error naming it."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a mapping of CDiT arguments, got {type(data).__name__}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"{source}: unknown CDiT argument(s) {unknown}; valid: {sorted(known)}")
        values = {}
        for name, value in data.items():
            kind = {"int": int, "float": float, "bool": bool}[known[name].type]
            ok = isinstance(value, bool) if kind is bool else (
                isinstance(value, (int, float)) and not isinstance(value, bool)
                and (kind is float or float(value).is_integer()))
            if not ok:
                raise ValueError(f"{source}: field {name!r} must be {kind.__name__}, got {value!r}")
            values[name] = kind(value)
        return cls(**values)


class CDiT(nn.Module):
    """NWM's CDiT. See the module docstring for the computation.

    Args are NWM's, plus:
        context_noise_embed: add `context_noise_embedder`, a per-context-frame noise-level
            embedding added to each frame's context tokens (before the LayerNorm). Its output
            layer is zero-initialised, so at init the function equals NWM's; when False the
            state_dict is exactly NWM's.
        action_scale: actions are multiplied by this before the sinusoidal embedding. NWM's
            embedding (max period 10000) barely varies over the small values of one step's motion
            (|dyaw| ~ 0.1 rad, normalised dy ~ 0.005); a larger scale spreads them over its
            frequencies. Adds no parameters; 1 = NWM's function exactly.
        time_scale: rel_t (the target's frame offset / 128) is multiplied by this before its
            sinusoidal embedding, for the same reason as action_scale: offsets of a few frames give
            rel_t ~ 0.01, where the embedding barely varies. 1 = NWM's function exactly.
        action_dropout: in training mode, each sample's action embedding is zeroed with this
            probability (drawn from the global RNG, which checkpoints record), so the same network
            also predicts without its action: what classifier-free guidance on the action
            (`models.guidance.ActionGuidance`) contrasts. 0 = NWM (never dropped).
        x0_residual: the first C output channels are a residual on the last context frame:
            `out[:, :C] = last_frame + net(...)`. Adds no parameters (the state_dict is unchanged);
            with adaLN-Zero a fresh model predicts exactly the last context frame, i.e. it starts
            as the copy-last baseline. Meaningful only as an x0 prediction (diffusion
            parameterization "x0"); the trainer refuses it with eps/v.
        generator: draw the initialisation from this generator (the global RNG is left
            untouched). Without it the global RNG is used in NWM's order, so
            `torch.manual_seed(s); CDiT(...)` reproduces NWM's initial weights exactly.
    """

    def __init__(self, input_size: int = 32, context_size: int = 2, patch_size: int = 2, in_channels: int = 4,
                 hidden_size: int = 1152, depth: int = 28, num_heads: int = 16, mlp_ratio: float = 4.0,
                 learn_sigma: bool = True, context_noise_embed: bool = False, x0_residual: bool = False,
                 action_scale: float = 1.0, action_dropout: float = 0.0, time_scale: float = 1.0,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.config = CDiTConfig(input_size, context_size, patch_size, in_channels, hidden_size, depth,
                                 num_heads, mlp_ratio, learn_sigma, context_noise_embed, x0_residual,
                                 float(action_scale), float(action_dropout), float(time_scale))
        if not 0.0 < time_scale < float("inf"):
            raise ValueError(f"time_scale must be a finite number > 0, got {time_scale}")
        self.time_scale = float(time_scale)
        if not 0.0 <= action_dropout < 1.0:
            raise ValueError(f"action_dropout must be in [0, 1), got {action_dropout}")
        self.action_dropout = float(action_dropout)
        if not 0.0 < action_scale < float("inf"):
            raise ValueError(f"action_scale must be a finite number > 0, got {action_scale}")
        self.action_scale = float(action_scale)
        if context_size < 1:
            raise ValueError(f"context_size must be >= 1, got {context_size}")
        self.context_size = context_size
        self.in_channels = in_channels
        self.out_channels = in_channels * 2 if learn_sigma else in_channels
        self.patch_size = patch_size
        self.hidden_size = hidden_size
        self.num_heads = num_heads
        self.learn_sigma = learn_sigma
        self.x0_residual = x0_residual

        # Default layer inits draw from the global RNG; with an explicit generator every one of
        # those values is overwritten below, so shield the caller's global RNG from them.
        guard = torch.random.fork_rng(devices=[]) if generator is not None else contextlib.nullcontext()
        with guard:
            # Registration order = NWM's (state_dict order and seeded-init reproducibility).
            self.x_embedder = PatchEmbed(input_size, patch_size, in_channels, hidden_size)
            self.t_embedder = TimestepEmbedder(hidden_size)
            self.y_embedder = ActionEmbedder(hidden_size)
            self.num_patches = self.x_embedder.num_patches
            # One learned position table per context frame plus one for the target frame.
            self.pos_embed = nn.Parameter(torch.zeros(context_size + 1, self.num_patches, hidden_size))
            self.blocks = nn.ModuleList(
                [CDiTBlock(hidden_size, num_heads, mlp_ratio, generator=generator) for _ in range(depth)]
            )
            self.final_layer = FinalLayer(hidden_size, patch_size, self.out_channels)
            self.time_embedder = TimestepEmbedder(hidden_size)
            self.context_noise_embedder = TimestepEmbedder(hidden_size) if context_noise_embed else None
        self.initialize_weights(generator)

    def initialize_weights(self, generator: torch.Generator | None = None) -> None:
        """NWM's init: xavier-uniform Linears with zero bias, pos_embed ~ N(0, 0.02^2), patch
        embedding xavier as a Linear, N(0, 0.02^2) embedder MLP weights, and adaLN-Zero: every
        modulation layer and the final layer zero, so a fresh model outputs exactly 0.
        (The cross-attention's in_proj/bias_k/bias_v keep nn.MultiheadAttention's own init.)"""
        def basic_init(module: nn.Module) -> None:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight, generator=generator)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

        self.apply(basic_init)
        nn.init.normal_(self.pos_embed, std=0.02, generator=generator)
        w = self.x_embedder.proj.weight.data
        # Fans of the flattened (D, C*p*p) matrix, i.e. initialised as the Linear it is.
        nn.init.xavier_uniform_(w.view(w.shape[0], -1), generator=generator)
        nn.init.zeros_(self.x_embedder.proj.bias)
        embedders = [self.y_embedder.x_emb, self.y_embedder.y_emb, self.y_embedder.angle_emb,
                     self.t_embedder, self.time_embedder]
        for emb in embedders:
            nn.init.normal_(emb.mlp[0].weight, std=0.02, generator=generator)
            nn.init.normal_(emb.mlp[2].weight, std=0.02, generator=generator)
        zero = [block.adaLN_modulation[-1] for block in self.blocks]
        zero += [self.final_layer.adaLN_modulation[-1], self.final_layer.linear]
        if self.context_noise_embedder is not None:
            nn.init.normal_(self.context_noise_embedder.mlp[0].weight, std=0.02, generator=generator)
            zero.append(self.context_noise_embedder.mlp[2])  # zero output: NWM's function at init
        for layer in zero:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    # ------------------------------------------------------------------ conditioning
    def embed_context(self, x_cond: torch.Tensor, context_noise_level: torch.Tensor | None = None) -> torch.Tensor:
        """Context tokens for `forward(..., context_tokens=...)`.

        x_cond: `(B, K, C, H, W)` context latents, oldest first (K = context_size).
        context_noise_level: `(B, K)` per-frame noise level, only with `context_noise_embed=True`:
            the diffusion timestep (original 1000-step numbering, like `t`; may be fractional)
            at which each context frame was noised; 0 = clean. None = all clean.
        Returns `(B, K*N, D)`: patch embedding + per-frame position embedding (+ noise-level
        embedding), LayerNorm-ed (the blocks' parameter-free `norm_cond`, applied once here).
        """
        if x_cond.ndim != 5 or x_cond.shape[1] != self.context_size or x_cond.shape[2] != self.in_channels:
            raise ValueError(
                f"expected x_cond of shape (B, {self.context_size}, {self.in_channels}, H, W), "
                f"got {tuple(x_cond.shape)}"
            )
        b, k = x_cond.shape[:2]
        tokens = self.x_embedder(x_cond.flatten(0, 1)).unflatten(0, (b, k)) + self.pos_embed[:k]
        if self.context_noise_embedder is not None:
            if context_noise_level is None:
                context_noise_level = torch.zeros(b, k, device=x_cond.device)
            if tuple(context_noise_level.shape) != (b, k):
                raise ValueError(f"expected context_noise_level of shape ({b}, {k}), "
                                 f"got {tuple(context_noise_level.shape)}")
            noise_emb = self.context_noise_embedder(context_noise_level.reshape(b * k))
            tokens = tokens + noise_emb.view(b, k, 1, self.hidden_size).to(tokens.dtype)
        elif context_noise_level is not None:
            raise ValueError("context_noise_level given, but this CDiT was built with context_noise_embed=False")
        return F.layer_norm(tokens.flatten(1, 2), (self.hidden_size,), eps=1e-6)

    def embed_frame_condition(self, y: torch.Tensor, rel_t: torch.Tensor) -> torch.Tensor:
        """The part of the adaLN condition that is fixed for one generated frame: `time_emb(rel_t) +
        action_emb(y)`, `(B, D)`. Sampling computes it once per frame and passes it to every
        denoising step as `forward(..., frame_condition=...)`; only `t_emb(t)` changes per step.

        y: `(B, 3)` normalised action; rel_t: `(B,)` target frame offset / 128.
        """
        if tuple(rel_t.shape) != (y.shape[0],):
            raise ValueError(f"expected rel_t of shape ({y.shape[0]},), got {tuple(rel_t.shape)}")
        return self.time_embedding(rel_t) + self.action_embedding(y)

    def time_embedding(self, rel_t: torch.Tensor) -> torch.Tensor:
        """`time_embedder(time_scale * rel_t)`, `(B, D)`."""
        return self.time_embedder(rel_t * self.time_scale if self.time_scale != 1.0 else rel_t)

    def action_embedding(self, y: torch.Tensor, drop: torch.Tensor | None = None) -> torch.Tensor:
        """`y_embedder(action_scale * y)`, `(B, D)`; rows where `drop` (B,) is True are zero, as are
        the rows training drops with probability `action_dropout`."""
        if self.action_scale != 1.0:
            y = y * self.action_scale
        emb = self.y_embedder(y)
        if self.training and self.action_dropout > 0:
            dropped = torch.rand(y.shape[0]) < self.action_dropout
            drop = dropped if drop is None else (drop.cpu() | dropped)
        if drop is not None:
            emb = emb * (~drop).to(emb.device, emb.dtype)[:, None]
        return emb

    def unconditional_frame_condition(self, rel_t: torch.Tensor) -> torch.Tensor:
        """`embed_frame_condition` with no action (its embedding zero, as action dropout trains it)."""
        return self.time_embedding(rel_t)

    def embed_condition(self, t: torch.Tensor, y: torch.Tensor, rel_t: torch.Tensor) -> torch.Tensor:
        """The vector every adaLN sees: `c (B, D) = t_emb(t) + (time_emb(rel_t) + action_emb(y))`.

        t: `(B,)` diffusion timestep in the ORIGINAL 1000-step numbering (int or float); y, rel_t:
        see `embed_frame_condition` (the same sum, so the cached and uncached paths agree bit for bit).
        """
        if tuple(t.shape) != (y.shape[0],):
            raise ValueError(f"expected t of shape ({y.shape[0]},), got {tuple(t.shape)}")
        return self.t_embedder(t) + self.embed_frame_condition(y, rel_t)

    # ------------------------------------------------------------------ forward
    def forward(self, x: torch.Tensor, t: torch.Tensor, y: torch.Tensor | None = None,
                x_cond: torch.Tensor | None = None, rel_t: torch.Tensor | None = None, *,
                context_tokens: torch.Tensor | None = None, context_noise_level: torch.Tensor | None = None,
                last_frame: torch.Tensor | None = None, frame_condition: torch.Tensor | None = None) -> torch.Tensor:
        """Predict noise (or x0, per the diffusion's parameterization; and variance values) for the target frame.

        x: `(B, C, H, W)` noisy target latent; t: `(B,)`; y: `(B, 3)`; rel_t: `(B,)`;
        x_cond: `(B, K, C, H, W)` context latents, OR context_tokens: `embed_context(x_cond)`
        `(B or 1, K*N, D)` computed once and reused across denoising steps (pass exactly one;
        a batch of 1 is broadcast, e.g. to many planning candidates).
        context_noise_level: `(B, K)`, see `embed_context` (only together with x_cond).
        last_frame: `(B or 1, C, H, W)`, only with x0_residual: the frame the residual is added
            to, needed with context_tokens (which no longer hold it); with x_cond it defaults to
            `x_cond[:, -1]` (given when that frame carries context noise: its clean version).
        frame_condition: `(B or 1, D)` = `embed_frame_condition(y, rel_t)`, given INSTEAD of y and
            rel_t (sampling reuses it across the denoising steps of a frame).
        Returns `(B, 2C, H, W)` (prediction, variance values) if learn_sigma else `(B, C, H, W)`.
        """
        if frame_condition is None and (y is None or rel_t is None):
            raise ValueError("CDiT.forward needs y (B, 3) and rel_t (B,) (the target frame offset / 128), "
                             "or frame_condition = embed_frame_condition(y, rel_t)")
        if frame_condition is not None and (y is not None or rel_t is not None):
            raise ValueError("CDiT.forward: frame_condition replaces y and rel_t; pass one or the other")
        if (x_cond is None) == (context_tokens is None):
            raise ValueError("CDiT.forward needs exactly one of x_cond or context_tokens")
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"expected x of shape (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        b = x.shape[0]
        last_frame = self._residual_base(x, x_cond, last_frame)
        tokens = self.x_embedder(x) + self.pos_embed[self.context_size:]
        if context_tokens is None:
            context_tokens = self.embed_context(x_cond, context_noise_level)
        else:
            if context_noise_level is not None:
                raise ValueError("context_noise_level is part of context_tokens; pass it to embed_context")
            expected = (self.context_size * self.num_patches, self.hidden_size)
            if context_tokens.ndim != 3 or tuple(context_tokens.shape[1:]) != expected \
                    or context_tokens.shape[0] not in (1, b):
                raise ValueError(f"expected context_tokens of shape ({b} or 1, {expected[0]}, {expected[1]}) "
                                 f"from embed_context, got {tuple(context_tokens.shape)}")
        if context_tokens.shape[0] != b:
            context_tokens = context_tokens.expand(b, -1, -1)
        if frame_condition is None:
            c = self.embed_condition(t, y, rel_t)
        else:
            if frame_condition.shape not in ((b, self.hidden_size), (1, self.hidden_size)) or tuple(t.shape) != (b,):
                raise ValueError(f"expected frame_condition of shape ({b} or 1, {self.hidden_size}) and t of shape "
                                 f"({b},), got {tuple(frame_condition.shape)} and {tuple(t.shape)}")
            c = self.t_embedder(t) + frame_condition
        for block in self.blocks:
            tokens = block(tokens, c, context_tokens)
        out = self.unpatchify(self.final_layer(tokens, c))
        if last_frame is None:
            return out
        c_in = self.in_channels
        return torch.cat([out[:, :c_in] + last_frame.to(out.dtype), out[:, c_in:]], dim=1)

    def _residual_base(self, x: torch.Tensor, x_cond: torch.Tensor | None,
                       last_frame: torch.Tensor | None) -> torch.Tensor | None:
        """The frame the x0 residual is added to (None without x0_residual), checked."""
        if not self.x0_residual:
            if last_frame is not None:
                raise ValueError("last_frame given, but this CDiT was built with x0_residual=False")
            return None
        if x_cond is not None and last_frame is None:
            return x_cond[:, -1]
        if last_frame is None:
            raise ValueError("CDiT.forward with x0_residual=True and context_tokens needs last_frame (B, C, H, W): "
                             "the last context frame, x_cond[:, -1], that the x0 residual is added to")
        if last_frame.ndim != 4 or tuple(last_frame.shape[1:]) != tuple(x.shape[1:]) \
                or last_frame.shape[0] not in (1, x.shape[0]):
            raise ValueError(f"expected last_frame of shape ({x.shape[0]} or 1, {', '.join(map(str, x.shape[1:]))}), "
                             f"got {tuple(last_frame.shape)}")
        return last_frame

    def unpatchify(self, tokens: torch.Tensor) -> torch.Tensor:
        """`(B, N, p*p*C_out) -> (B, C_out, H, W)`; per token the values are ordered (p_row, p_col, C)."""
        b = tokens.shape[0]
        g, p, c = self.x_embedder.grid_size, self.patch_size, self.out_channels
        x = tokens.reshape(b, g, g, p, p, c).permute(0, 5, 1, 3, 2, 4)
        return x.reshape(b, c, g * p, g * p)
