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

Calling convention: `cond = model.condition(x_cond, y, rel_t)` checks and embeds everything that
is fixed for one target frame (the context tokens, with the parameter-free LayerNorm every block
applies to them, and `time_emb + action_emb`) into a `Conditioning`; `model(x, t, cond)` adds only
`t_emb(t)`, so a sampler embeds the context once per frame, not once per denoising step.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn as nn
import torch.nn.functional as F

from arforcing.models.conditioning import Conditioning, check_forward, check_inputs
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
    def condition(self, x_cond: torch.Tensor, y: torch.Tensor, rel_t: torch.Tensor, *,
                  context_noise_level: torch.Tensor | None = None, last_frame: torch.Tensor | None = None,
                  drop_action: torch.Tensor | None = None) -> Conditioning:
        """The `cond` of `forward`: checks the arguments (a ValueError names the first that does not
        fit) and embeds them.

        x_cond: `(B, K, C, H, W)` context latents, oldest first (K = context_size).
        y: `(B, 3)` normalised action; rel_t: `(B,)` target frame offset / 128.
        context_noise_level: `(B, K)`, only with `context_noise_embed=True`: the diffusion timestep
            (original 1000-step numbering, like `t`; may be fractional) at which each context frame
            was noised; 0 = clean. None = all clean.
        last_frame: `(B, C, H, W)`, only with `x0_residual=True`: the frame the x0 residual is added
            to, when it is not `x_cond[:, -1]` (a last context frame seen with context noise: its
            clean version). None = `x_cond[:, -1]`.
        drop_action: `(B,)` bool, True where the prediction is made without its action (the action
            embedding zeroed, as `action_dropout` trains it).
        """
        check_inputs(self.config, x_cond, y, rel_t, context_noise_level, last_frame, drop_action)
        if self.x0_residual and last_frame is None:
            last_frame = x_cond[:, -1]
        return Conditioning(context_tokens=self._embed_context(x_cond, context_noise_level),
                            frame_embedding=self.time_embedding(rel_t) + self.action_embedding(y, drop_action),
                            last_frame=last_frame)

    def _embed_context(self, x_cond: torch.Tensor, context_noise_level: torch.Tensor | None) -> torch.Tensor:
        """`(B, K*N, D)`: patch embedding + per-frame position embedding (+ noise-level embedding),
        LayerNorm-ed (the blocks' parameter-free `norm_cond`, applied once here)."""
        b, k = x_cond.shape[:2]
        tokens = self.x_embedder(x_cond.flatten(0, 1)).unflatten(0, (b, k)) + self.pos_embed[:k]
        if self.context_noise_embedder is not None:
            if context_noise_level is None:
                context_noise_level = torch.zeros(b, k, device=x_cond.device)
            noise_emb = self.context_noise_embedder(context_noise_level.reshape(b * k))
            tokens = tokens + noise_emb.view(b, k, 1, self.hidden_size).to(tokens.dtype)
        return F.layer_norm(tokens.flatten(1, 2), (self.hidden_size,), eps=1e-6)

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

    # ------------------------------------------------------------------ forward
    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: Conditioning) -> torch.Tensor:
        """Predict noise (or x0, per the diffusion's parameterization; and variance values) for the target frame.

        x: `(B, C, H, W)` noisy target latent; t: `(B,)` diffusion timestep in the ORIGINAL 1000-step
        numbering (int or float); cond: `self.condition(x_cond, y, rel_t, ...)` for the same B.
        Returns `(B, 2C, H, W)` (prediction, variance values) if learn_sigma else `(B, C, H, W)`.
        """
        check_forward(self.config, self.context_size * self.num_patches, self.hidden_size, x, t, cond)
        tokens = self.x_embedder(x) + self.pos_embed[self.context_size:]
        c = self.t_embedder(t) + cond.frame_embedding
        for block in self.blocks:
            tokens = block(tokens, c, cond.context_tokens)
        out = self.unpatchify(self.final_layer(tokens, c))
        if cond.last_frame is None:
            return out
        # x0 = last context frame + net on the prediction channels; the variance values stay as they are
        c_in = self.in_channels
        return torch.cat([out[:, :c_in] + cond.last_frame.to(out.dtype), out[:, c_in:]], dim=1)

    def unpatchify(self, tokens: torch.Tensor) -> torch.Tensor:
        """`(B, N, p*p*C_out) -> (B, C_out, H, W)`; per token the values are ordered (p_row, p_col, C)."""
        b = tokens.shape[0]
        g, p, c = self.x_embedder.grid_size, self.patch_size, self.out_channels
        x = tokens.reshape(b, g, g, p, p, c).permute(0, 5, 1, 3, 2, 4)
        return x.reshape(b, c, g * p, g * p)
