"""How a config becomes the modules that train and sample: model, diffusion, tokenizer.

    model, diffusion, tokenizer = build_model(cfg), build_diffusion(cfg), build_tokenizer(cfg)

Training (`training.build`), evaluation (`evaluation.world_model`), planning, the demo and the
benchmarks all build through these functions, so the way a config becomes modules is written down
once. Which directory a path is, and its weights, is `utils.artifacts.resolve`.
"""

from __future__ import annotations

from typing import Any

import torch

from arforcing.config import Config, ConfigError
from arforcing.diffusion import create_diffusion
from arforcing.models import CDiT_models


def check_model_diffusion(cfg: Config) -> None:
    """Model options that constrain the diffusion: a residual on the last frame is an x0 prediction."""
    if cfg.model.x0_residual and cfg.diffusion.parameterization != "x0":
        raise ConfigError(
            f"model.x0_residual = true needs diffusion.parameterization = x0, got "
            f"{cfg.diffusion.parameterization!r}: the residual is added to the last context frame, which is "
            "only meaningful for an x0 prediction (not for eps or v)")


def build_model(cfg: Config) -> torch.nn.Module:
    """The CDiT of `cfg.model`, initialised from a generator seeded by `train.seed` (same on every rank)."""
    m = cfg.model
    if m.name not in CDiT_models:
        raise ValueError(f"model.name = {m.name!r}: expected one of {', '.join(sorted(CDiT_models))}")
    check_model_diffusion(cfg)
    return CDiT_models[m.name](**m.options(), generator=torch.Generator().manual_seed(cfg.train.seed))


def build_diffusion(cfg: Config):
    check_model_diffusion(cfg)
    d = cfg.diffusion
    return create_diffusion("", noise_schedule=d.noise_schedule, learn_sigma=cfg.model.learn_sigma,
                            diffusion_steps=d.diffusion_steps, parameterization=d.parameterization)


def build_tokenizer(cfg: Config):
    from arforcing.tokenizers import get_tokenizer

    d = cfg.data
    kwargs: dict[str, Any] = {}
    if d.tokenizer == "pixel":
        kwargs["resolution"] = d.pixel_resolution or None
    elif d.tokenizer_path:
        kwargs["path"] = d.tokenizer_path
    return get_tokenizer(d.tokenizer, **kwargs)


def check_latent_shape(cfg: Config, shape: tuple[int, int, int], where: str) -> None:
    want = (cfg.model.in_channels, cfg.model.input_size, cfg.model.input_size)
    if tuple(shape) != want:
        raise ValueError(
            f"{where} gives latents of shape {tuple(shape)}, but the model expects (model.in_channels, "
            f"model.input_size, model.input_size) = {want}; set those fields (or data.image_size) to match"
        )
