"""NoMaD: a goal-masked transformer encoder and a diffusion head that samples action sequences.

Architecture (module names as in the published model, so `nomad.pth` loads strictly):
- `vision_encoder.obs_encoder`: an EfficientNet (`efficientnet_pytorch`, B0 in the published
  size, BatchNorm replaced by GroupNorm with 16 channels per group) applied to each of the K+1
  observation frames; `vision_encoder.goal_encoder`: the same on current frame + goal (6
  channels). Both are pooled and projected to `encoding_size` (`compress_obs_enc`,
  `compress_goal_enc`), giving K+2 tokens plus a sinusoidal position buffer
  (`positional_encoding.pos_enc`, (1, K+2, E)).
- a pre-norm transformer encoder (`sa_encoder`; `sa_layer` is the template layer it copies).
  A goal mask (1 = hide the goal) drops the goal token from attention and from the average of
  the output tokens; the average is the E-dim condition.
- `dist_pred_net` (E -> E/4 -> E/16 -> 1): frames to the goal.
- `noise_pred_net`: a `ConditionalUnet1D` on (B, L, 2) normalised per-step displacements.
Sampling uses diffusers' `DDPMScheduler` (squaredcos_cap_v2, clip_sample, epsilon prediction).
Published size: K = 3, L = 8, 96x96 frames, EfficientNet-B0, E = 256, 19,049,675 parameters.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from arforcing.policies.unet1d import ConditionalUnet1D


@dataclass
class NoMaDConfig:
    context_size: int = 3  # K past frames (the input has K + 1)
    len_traj_pred: int = 8  # L action steps
    encoding_size: int = 256
    attn_heads: int = 4
    attn_layers: int = 4
    ff_dim_factor: int = 4
    down_dims: list[int] = field(default_factory=lambda: [64, 128, 256])
    diffusion_step_embed_dim: int = 256
    diffusion_steps: int = 10
    # EfficientNet-B0 scaled by these (1, 1: the published encoder); channel counts rounded to
    # multiples of `depth_divisor` (16 keeps every GroupNorm at 16 channels per group)
    width_coefficient: float = 1.0
    depth_coefficient: float = 1.0
    depth_divisor: int = 8
    norm_group_channels: int = 16  # channels per GroupNorm group in the encoders
    # stride of EfficientNet's first MBConv stage (1 as published; 2 quarters the pixels every later
    # block sees, which is most of a small encoder's cost; no parameter changes)
    first_stage_stride: int = 1
    include_top: bool = True  # the unused 1000-way `_fc` head is part of the published state dict
    action_min: list[float] = field(default_factory=lambda: [-2.5, -4.0])  # per-step dx, dy bounds
    action_max: list[float] = field(default_factory=lambda: [5.0, 4.0])
    image_width: int = 96
    image_height: int = 96

    @property
    def kind(self) -> str:
        return "nomad"

    def to_dict(self) -> dict:
        return {"kind": "nomad", **asdict(self)}


def replace_batchnorm(module: nn.Module, channels_per_group: int = 16) -> nn.Module:
    """Swap every BatchNorm2d below `module` for GroupNorm(c // channels_per_group, c), in place
    (floor division, as published: B0's 24-channel norms get one group)."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            c = child.num_features
            if c < channels_per_group:
                raise ValueError(f"GroupNorm swap: {name} has {c} channels, fewer than {channels_per_group}; "
                                 "raise depth_divisor or width_coefficient")
            setattr(module, name, nn.GroupNorm(c // channels_per_group, c))
        else:
            replace_batchnorm(child, channels_per_group)
    return module


def efficientnet(in_channels: int, config: NoMaDConfig) -> nn.Module:
    try:
        from efficientnet_pytorch import EfficientNet
    except ImportError as err:  # declared in pyproject; a clear message if the install lacks it
        raise ImportError("NoMaD needs the efficientnet_pytorch package (pip install efficientnet_pytorch)") from err
    from efficientnet_pytorch.utils import get_model_params

    overrides = {"include_top": config.include_top, "depth_divisor": config.depth_divisor}
    if config.width_coefficient != 1.0 or config.depth_coefficient != 1.0:
        overrides.update(width_coefficient=config.width_coefficient, depth_coefficient=config.depth_coefficient)
    if config.first_stage_stride not in (1, 2):
        raise ValueError(f"NoMaD first_stage_stride {config.first_stage_stride}: expected 1 or 2")
    blocks, params = get_model_params("efficientnet-b0", overrides)  # what EfficientNet.from_name builds
    blocks[0] = blocks[0]._replace(stride=[config.first_stage_stride])
    net = EfficientNet(blocks, params)
    net._change_in_channels(in_channels)
    return replace_batchnorm(net, config.norm_group_channels)


class PositionalEncoding(nn.Module):
    """Adds the fixed sinusoidal table `pos_enc` (1, n, d): sin on even, cos on odd features."""

    def __init__(self, d_model: int, max_seq_len: int):
        super().__init__()
        pos = torch.arange(max_seq_len, dtype=torch.float32)[:, None]
        div = torch.exp(torch.arange(0, d_model, 2).float() * (-math.log(10000.0) / d_model))
        table = torch.zeros(max_seq_len, d_model)
        table[:, 0::2] = torch.sin(pos * div)
        table[:, 1::2] = torch.cos(pos * div)
        self.register_buffer("pos_enc", table[None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pos_enc[:, : x.shape[1]]


class NoMaDEncoder(nn.Module):
    """forward(obs (B, 3(K+1), H, W), goal (B, 3, H, W), goal_mask (B,) 1 = hide) -> (B, E)."""

    def __init__(self, config: NoMaDConfig):
        super().__init__()
        c = config
        self.context_size = c.context_size
        self.obs_encoder = efficientnet(3, c)
        self.goal_encoder = efficientnet(6, c)
        e = c.encoding_size
        n_obs, n_goal = self.obs_encoder._conv_head.out_channels, self.goal_encoder._conv_head.out_channels
        self.compress_obs_enc = nn.Linear(n_obs, e) if n_obs != e else nn.Identity()
        self.compress_goal_enc = nn.Linear(n_goal, e) if n_goal != e else nn.Identity()
        self.positional_encoding = PositionalEncoding(e, c.context_size + 2)
        self.sa_layer = nn.TransformerEncoderLayer(d_model=e, nhead=c.attn_heads, dim_feedforward=c.ff_dim_factor * e,
                                                   activation="gelu", batch_first=True, norm_first=True)
        self.sa_encoder = nn.TransformerEncoder(self.sa_layer, num_layers=c.attn_layers, enable_nested_tensor=False)

    @staticmethod
    def _features(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        z = net._avg_pooling(net.extract_features(x)).flatten(1)
        return net._dropout(z) if hasattr(net, "_dropout") else z

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, goal_mask: torch.Tensor) -> torch.Tensor:
        b, n = obs.shape[0], self.context_size + 1
        if obs.shape[1] != 3 * n or goal.shape[1] != 3:
            raise ValueError(f"NoMaD expects obs with {3 * n} channels and a 3-channel goal, got "
                             f"{tuple(obs.shape)} and {tuple(goal.shape)}")
        goal_tok = self.compress_goal_enc(self._features(self.goal_encoder, torch.cat((obs[:, -3:], goal), dim=1)))
        frames = obs.reshape(b, n, 3, *obs.shape[2:]).transpose(0, 1).flatten(0, 1)  # frame-major, as published
        obs_tok = self.compress_obs_enc(self._features(self.obs_encoder, frames)).reshape(n, b, -1).transpose(0, 1)
        tokens = self.positional_encoding(torch.cat((obs_tok, goal_tok[:, None]), dim=1))
        hide = goal_mask.to(torch.bool)
        pad = torch.zeros(b, n + 1, dtype=torch.bool, device=obs.device)
        pad[:, -1] = hide
        out = self.sa_encoder(tokens, src_key_padding_mask=pad)
        keep = (~pad).float()[..., None]
        return (out * keep).sum(dim=1) / keep.sum(dim=1)


class DenseNetwork(nn.Module):
    """E -> E/4 -> E/16 -> 1 with ReLUs (the distance head)."""

    def __init__(self, embedding_dim: int):
        super().__init__()
        e = embedding_dim
        self.network = nn.Sequential(nn.Linear(e, e // 4), nn.ReLU(), nn.Linear(e // 4, e // 16), nn.ReLU(),
                                     nn.Linear(e // 16, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


def make_scheduler(steps: int):
    """NoMaD's DDPM noise schedule (diffusers)."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(num_train_timesteps=steps, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                         prediction_type="epsilon")


class NoMaD(nn.Module):
    """Encoder, noise network and distance head; `sample_actions` draws normalised action sequences."""

    def __init__(self, config: NoMaDConfig):
        super().__init__()
        self.config = config
        c = config
        self.vision_encoder = NoMaDEncoder(c)
        self.noise_pred_net = ConditionalUnet1D(input_dim=2, global_cond_dim=c.encoding_size,
                                                diffusion_step_embed_dim=c.diffusion_step_embed_dim,
                                                down_dims=c.down_dims)
        self.dist_pred_net = DenseNetwork(c.encoding_size)
        self.scheduler = make_scheduler(c.diffusion_steps)

    def encode(self, obs: torch.Tensor, goal: torch.Tensor, goal_mask: torch.Tensor) -> torch.Tensor:
        return self.vision_encoder(obs, goal, goal_mask)

    @torch.no_grad()
    def sample_actions(self, cond: torch.Tensor, n_samples: int, generator: torch.Generator) -> torch.Tensor:
        """cond (B, E) -> (B, n_samples, L, 2) normalised per-step displacements in [-1, 1]."""
        c = self.config
        cond = cond.repeat_interleave(n_samples, dim=0)
        x = torch.randn((cond.shape[0], c.len_traj_pred, 2), generator=generator,
                        device=generator.device).to(cond)
        self.scheduler.set_timesteps(c.diffusion_steps)
        for t in self.scheduler.timesteps:
            eps = self.noise_pred_net(x, t.to(cond.device), cond)
            x = self.scheduler.step(eps, t, x, generator=generator).prev_sample
        return x.reshape(-1, n_samples, c.len_traj_pred, 2)
