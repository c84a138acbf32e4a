"""Input embedders of the CDiT: patches, scalar (timestep-like) values and actions.

Parameter names and shapes follow NWM's CDiT (itself DiT's), so NWM checkpoints load unchanged:
`x_embedder.proj.*`, `t_embedder.mlp.{0,2}.*`, `y_embedder.{x_emb,y_emb,angle_emb}.mlp.{0,2}.*`.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

FREQUENCY_EMBEDDING_SIZE = 256


class PatchEmbed(nn.Module):
    """Non-overlapping patch embedding: `(B, C, S, S) -> (B, (S/p)^2, D)`, row-major patch order.

    A strided convolution, exactly timm's `PatchEmbed` with `flatten=True` and no norm layer.
    """

    def __init__(self, input_size: int, patch_size: int, in_channels: int, hidden_size: int):
        super().__init__()
        if input_size % patch_size:
            raise ValueError(f"input_size {input_size} is not a multiple of patch_size {patch_size}")
        self.input_size = input_size
        self.patch_size = patch_size
        self.grid_size = input_size // patch_size
        self.num_patches = self.grid_size**2
        self.proj = nn.Conv2d(in_channels, hidden_size, kernel_size=patch_size, stride=patch_size, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2:] != (self.input_size, self.input_size):
            raise ValueError(
                f"expected latents of spatial size {self.input_size}x{self.input_size}, got {tuple(x.shape)}"
            )
        return self.proj(x).flatten(2).transpose(1, 2)


def sinusoidal_embedding(t: torch.Tensor, dim: int = FREQUENCY_EMBEDDING_SIZE, max_period: float = 10000.0) -> torch.Tensor:
    """GLIDE/DiT frequency embedding of scalars: `t (B,)` (may be fractional) -> `(B, dim)` float32.

    Layout is `[cos(t f_0) .. cos(t f_{h-1}), sin(t f_0) .. sin(t f_{h-1})]` with
    `f_i = max_period^(-i/h)`, `h = dim // 2` (cosines first, as NWM/DiT).
    """
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    )
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """Scalar -> vector: sinusoidal features (256) -> Linear -> SiLU -> Linear. `t (B,) -> (B, D)`.

    Used for the diffusion timestep (`t_embedder`), the relative target time (`time_embedder`),
    each action component (`y_embedder.*`) and the optional per-context-frame noise level.
    """

    def __init__(self, hidden_size: int, frequency_embedding_size: int = FREQUENCY_EMBEDDING_SIZE):
        super().__init__()
        self.frequency_embedding_size = frequency_embedding_size
        self.mlp = nn.Sequential(
            nn.Linear(frequency_embedding_size, hidden_size, bias=True),
            nn.SiLU(),
            nn.Linear(hidden_size, hidden_size, bias=True),
        )

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        # Features are float32 as in NWM; cast to the weights' dtype for fp64/bf16 models
        # (a no-op for fp32 weights, where autocast casts inside the Linear).
        freq = sinusoidal_embedding(t, self.frequency_embedding_size)
        return self.mlp(freq.to(self.mlp[0].weight.dtype))


class ActionEmbedder(nn.Module):
    """Action `[dx, dy, dyaw]` `(B, 3) -> (B, D)`: one TimestepEmbedder per component, concatenated.

    The width is split `D//3, D//3, D - 2*(D//3)` (e.g. 21/21/22 for D=64, 384 each for D=1152).
    """

    def __init__(self, hidden_size: int, frequency_embedding_size: int = FREQUENCY_EMBEDDING_SIZE):
        super().__init__()
        part = hidden_size // 3
        self.x_emb = TimestepEmbedder(part, frequency_embedding_size)
        self.y_emb = TimestepEmbedder(part, frequency_embedding_size)
        self.angle_emb = TimestepEmbedder(hidden_size - 2 * part, frequency_embedding_size)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        if y.ndim != 2 or y.shape[1] != 3:
            raise ValueError(f"expected actions y of shape (B, 3), got {tuple(y.shape)}")
        return torch.cat([self.x_emb(y[:, 0]), self.y_emb(y[:, 1]), self.angle_emb(y[:, 2])], dim=-1)
