"""Build the trainer's components from a `Config`: model, diffusion, initial weights, data.

Kept apart from the loop so the trainer itself never imports a concrete model or dataset; tests
and benchmarks construct their own components and call `Trainer` directly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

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
    return CDiT_models[m.name](
        input_size=m.input_size, context_size=m.context_size, in_channels=m.in_channels,
        learn_sigma=m.learn_sigma, context_noise_embed=m.context_noise_embed, x0_residual=m.x0_residual,
        generator=torch.Generator().manual_seed(cfg.train.seed),
    )


def build_diffusion(cfg: Config):
    check_model_diffusion(cfg)
    d = cfg.diffusion
    return create_diffusion("", noise_schedule=d.noise_schedule, learn_sigma=cfg.model.learn_sigma,
                            diffusion_steps=d.diffusion_steps, parameterization=d.parameterization)


def _fill_new_modules(state: dict[str, torch.Tensor], model: torch.nn.Module, source: str) -> dict:
    """Add the keys of options NWM lacks (the zero-initialised context-noise embedder) from `model`."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    if missing and all(k.startswith("context_noise_embedder.") for k in missing):
        return {**state, **{k: own[k] for k in missing}}
    return state


def load_init_state(cfg: Config, model: torch.nn.Module | None = None) -> dict[str, dict] | None:
    """{"model": state_dict, "ema": state_dict} for `cfg.init`, or None for a scratch start.

    ours: a checkpoint of this trainer (run dir, checkpoints/, latest or step dir) or a model
          directory written by `arforcing.models.checkpoint.save_model`: its model and EMA weights.
    nwm:  an NWM `.pth.tar`: its EMA weights become both the initial model and the EMA.
    `model` (the freshly built one) supplies weights for options the source lacks.
    """
    kind, path = cfg.init.kind, cfg.init.path
    if kind == "scratch":
        return None
    if kind == "ours":
        from arforcing.training.checkpoint import resolve_checkpoint

        directory = resolve_checkpoint(path) if not (Path(path) / "config.json").is_file() else Path(path)
        ema_file = directory / "ema.safetensors"
        state = {"model": load_file(str(directory / "model.safetensors")),
                 "ema": load_file(str(ema_file if ema_file.is_file() else directory / "model.safetensors"))}
    elif kind == "nwm":
        from arforcing.models.checkpoint import load_nwm_checkpoint

        nwm_model, _, _ = load_nwm_checkpoint(path, which="ema")
        ema = {k: v.detach().clone() for k, v in nwm_model.state_dict().items()}
        state = {"model": ema, "ema": {k: v.clone() for k, v in ema.items()}}
    else:
        raise ValueError(f"init.kind = {kind!r}: expected scratch, ours or nwm")
    if model is not None:
        state = {k: _fill_new_modules(v, model, path) for k, v in state.items()}
    return state


def build_components(cfg: Config) -> dict[str, Any]:
    """model, diffusion, dataset, tokenizer, encode_frames, init_state for `Trainer(cfg, ...)`."""
    from arforcing.training.data import build_dataset

    model = build_model(cfg)
    data = build_dataset(cfg)
    return {"model": model, "diffusion": build_diffusion(cfg), "init_state": load_init_state(cfg, model), **data}
