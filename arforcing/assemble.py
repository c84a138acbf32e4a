"""The one place that opens a training run or a model directory and assembles what samples from it.

    source = open_weights(path)            # a run dir, its checkpoints/, `latest`, a step dir, or a
                                            # model dir (config.json + model.safetensors [+ ema])
    model, diffusion, tokenizer = build_model(cfg), build_diffusion(cfg), build_tokenizer(cfg)

Training (`training.build`: initial weights), evaluation (`evaluation.world_model`), planning, the
demo and the benchmarks all go through these functions, so a run directory's layout and the way a
config becomes modules are written down once.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from arforcing.config import Config, ConfigError
from arforcing.diffusion import create_diffusion
from arforcing.models import CDiT_models


# a training run's numbered checkpoints: DIR/checkpoints/step_00001000/ (arforcing.training.checkpoint writes them)
STEP_DIR = re.compile(r"^step_(\d{8})$")


def step_dir_name(step: int) -> str:
    return f"step_{step:08d}"


def complete_checkpoints(ckpt_root: Path) -> list[tuple[int, Path]]:
    """(step, dir) of every complete numbered checkpoint, oldest first."""
    if not ckpt_root.is_dir():
        return []
    found = []
    for entry in ckpt_root.iterdir():
        m = STEP_DIR.match(entry.name)
        if m and entry.is_dir() and (entry / "state.json").is_file():
            found.append((int(m.group(1)), entry))
    return sorted(found)


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory from: a run dir, its checkpoints/ dir, `latest` or a step dir."""
    p = Path(path)
    if (p / "state.json").is_file():
        return p
    for root in (p / "checkpoints", p):
        latest = root / "latest"
        if latest.exists() and (latest / "state.json").is_file():
            # the step directory `latest` points to, in the caller's form (relative stays relative:
            # results recorded from a fresh and from a resumed run then name the same path)
            return root / os.readlink(latest) if latest.is_symlink() else latest
        found = complete_checkpoints(root)
        if found:
            return found[-1][1]
    raise FileNotFoundError(f"no complete checkpoint under {p} (expected state.json, checkpoints/latest or step_*)")


@dataclass(frozen=True)
class WeightsSource:
    """Where a model's weights live.

    kind: "training-checkpoint" (a step dir with config.yaml, model/ema.safetensors, state.json) or
    "model-dir" (written by `models.checkpoint.save_model`: config.json, model.safetensors [+ EMA]).
    model / ema: the weight files (ema None when the directory holds none).
    """

    kind: str
    directory: Path
    model: Path
    ema: Path | None

    def weights(self, which: str) -> Path:
        if which not in ("ema", "model"):
            raise ValueError(f"which must be 'ema' or 'model', got {which!r}")
        if which == "ema":
            if self.ema is None:
                raise FileNotFoundError(f"{self.directory}: holds no EMA weights; use which='model'")
            return self.ema
        return self.model


def open_weights(path: str | Path) -> WeightsSource:
    """The weights of a training run (any of its directories) or of a model directory."""
    from arforcing.models.checkpoint import EMA_FILE, MODEL_FILE, read_model_config

    p = Path(path)
    if (p / "config.json").is_file() or (p.is_file() and p.name == "config.json"):
        directory = p if p.is_dir() else p.parent
        _, raw = read_model_config(directory)
        ema = directory / raw["ema_file"] if raw.get("ema_file") else None
        return WeightsSource("model-dir", directory, directory / MODEL_FILE, ema)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such run or model directory")
    step = resolve_checkpoint(p)
    if (step / "config.json").is_file():
        read_model_config(step)  # refuses a policy run's checkpoint, naming it as one
    ema = step / EMA_FILE
    return WeightsSource("training-checkpoint", step, step / MODEL_FILE, ema if ema.is_file() else None)


def load_weights_into(model: torch.nn.Module, file: str | Path) -> str:
    """Load `file` into `model` after checking its digest and its keys and shapes; returns its SHA-256.

    Every reader of a run's or model directory's weights goes through here (or `models.checkpoint.
    load_model`): a damaged file (`CorruptWeightsError`, exit 1), an unreadable one and weights of
    another architecture (`CheckpointError`, exit 2) are reported by name, never as a traceback."""
    from arforcing.models.checkpoint import check_state_dict, read_safetensors
    from arforcing.utils.digest import verify_weights

    sha = verify_weights(file)
    state = read_safetensors(file)
    check_state_dict(model, state, str(file))
    model.load_state_dict(state, strict=True)
    return sha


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
