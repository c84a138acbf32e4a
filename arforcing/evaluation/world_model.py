"""A trained world model ready for evaluation: weights + diffusion + tokenizer + what it was trained on.

`load_world_model(path)` accepts
- a training run: the run dir, its `checkpoints/`, `latest` or a `step_*` dir (config.yaml inside);
- a model directory written by `save_model` (config.json), e.g. an imported NWM checkpoint. Such a
  directory has no training config; the tokenizer and image size then come from `config.yaml` next
  to it if present, else from `overrides` (NWM's own setting, sd-vae at 8x the latent size, is the
  default for 4-channel models).
`CheckpointPredictor` adapts it to the visual evaluation's `Predictor` protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch

from arforcing.config import Config, load_config
from arforcing.context import ContextUpdate
from arforcing.training.objectives import objective_class  # also registers the schedules a run's config names
from arforcing.utils.artifacts import Artifact, resolve


@dataclass
class WorldModel:
    model: torch.nn.Module
    diffusion: object
    tokenizer: object
    config: Config  # training config (or the one reconstructed for a bare model dir)
    weights_file: Path
    weights_sha256: str
    source: str  # "training-checkpoint" | "model-dir"

    @property
    def image_size(self) -> int:
        return self.config.data.image_size

    @property
    def context_size(self) -> int:
        return self.config.model.context_size

    @property
    def len_traj_pred(self) -> int:
        """Frames of the longest self-generated context window trained on (1: ground truth only)."""
        obj = self.config.objective
        return objective_class(obj.name).horizon(obj)


def sampler_timesteps(diffusion, steps: int | str | None) -> list[int]:
    """The model timesteps one frame's sampler visits, first (noisiest) to last."""
    from arforcing.diffusion.respace import chain_timesteps

    if steps is None:
        return [int(t) for t in reversed(diffusion.timestep_map)]
    return chain_timesteps(len(diffusion.original_betas), steps)


def _model_dir_config(artifact: Artifact, overrides: dict) -> Config:
    from arforcing.models.checkpoint import cdit_config

    cdit, directory = cdit_config(artifact), artifact.directory
    for candidate in (directory / "config.yaml", directory.parent / "config.yaml"):
        if candidate.is_file():
            cfg = load_config(candidate)
            break
    else:
        cfg = Config()
        cfg.data.image_size = cdit.input_size * 8 if cdit.in_channels == 4 else cdit.input_size
        cfg.data.tokenizer = "sd-vae" if cdit.in_channels == 4 else "pixel"
        # unknown training schedule: Config()'s parallel counts it as no rollout training
        if cdit.x0_residual:
            cfg.diffusion.parameterization = "x0"  # the only parameterisation a residual model is trained with
    m = cfg.model
    m.input_size, m.context_size, m.in_channels = cdit.input_size, cdit.context_size, cdit.in_channels
    m.learn_sigma, m.context_noise_embed = cdit.learn_sigma, cdit.context_noise_embed
    m.x0_residual, m.action_scale, m.action_dropout = cdit.x0_residual, cdit.action_scale, cdit.action_dropout
    m.time_scale = cdit.time_scale
    for key, value in overrides.items():
        setattr(cfg.data, key, value)
    return cfg


def _run_config(artifact: Artifact, overrides: dict) -> Config:
    cfg = load_config(artifact.directory / "config.yaml")
    for key, value in overrides.items():
        if getattr(cfg.data, key) != value:
            raise ValueError(f"{artifact.directory}: trained with data.{key} = {getattr(cfg.data, key)!r}; "
                             f"--{key.replace('_', '-')} {value!r} contradicts it")
    return cfg


def load_world_model(path: str | Path, *, which: str = "ema", device: str | torch.device = "cpu",
                     tokenizer: str | None = None, tokenizer_path: str | None = None,
                     image_size: int | None = None) -> WorldModel:
    """Load everything needed to sample from a checkpoint (see module docstring)."""
    import sys

    from arforcing.assemble import build_diffusion, build_tokenizer, check_latent_shape
    from arforcing.models.checkpoint import cdit_config, load_weights
    from arforcing.models.registry import model_config

    overrides = {k: v for k, v in (("tokenizer", tokenizer), ("tokenizer_path", tokenizer_path),
                                   ("image_size", image_size)) if v is not None}
    if which not in ("ema", "model"):
        raise ValueError(f"which must be 'ema' or 'model', got {which!r}")
    artifact = resolve(path, ("cdit", "checkpoint"))
    in_run = artifact.state is not None
    cfg = _run_config(artifact, overrides) if in_run else _model_dir_config(artifact, overrides)
    if not in_run and which == "ema" and "ema" not in artifact.files:
        print(f"note: {artifact.directory} has no EMA weights; evaluating its model weights", file=sys.stderr)
        which = "model"
    # a run's weights must be those of the architecture its config.yaml trained (the config evaluated with)
    cdit = model_config(cfg.model.name, **cfg.model.options()) if in_run else cdit_config(artifact)
    weights = artifact.weights(which)
    model, sha = load_weights(cdit, weights, device)
    tok = build_tokenizer(cfg)
    if hasattr(tok, "to"):
        tok = tok.to(device)
    # the model must be able to consume this tokenizer's latents at the configured image size
    check_latent_shape(cfg, tok.latent_shape(cfg.data.image_size), f"tokenizer {tok.identity()} at {cfg.data.image_size} px")
    source = "training-checkpoint" if in_run else "model-dir"
    return WorldModel(model.eval(), build_diffusion(cfg), tok, cfg, weights, sha, source)


def clip_applies(tokenizer, requested: bool) -> bool:
    """Whether x̂0 is clipped to [-1, 1]: only where it is requested and the latents live there."""
    return bool(requested) and bool(getattr(tokenizer, "bounded_latents", False))


class CheckpointPredictor:
    """`Predictor` over a `WorldModel`: encode context images, sample latents, decode to images.

    clip_denoised: clip every x̂0 to [-1, 1] while sampling (off = NWM's evaluation; a cheap guard
    for pixel-space x0 models). It applies only where the latents live in [-1, 1] (a pixel
    tokenizer, `Tokenizer.bounded_latents`); for a learned latent it is ignored (the decoded image
    is clamped to [-1, 1] in every case), and `identity()` records what applied.
    """

    def __init__(self, wm: WorldModel, *, sampler: str = "ddim", steps: int | str | None = 10,
                 update: ContextUpdate = ContextUpdate(), checkpoint: str | Path | None = None, device="cpu",
                 clip_denoised: bool = False, action_guidance: float = 1.0):
        self.wm, self.sampler, self.steps, self.update = wm, sampler, steps, update
        self.action_guidance = float(action_guidance)
        self.model = wm.model
        if self.action_guidance != 1.0:
            from arforcing.models.guidance import ActionGuidance

            self.model = ActionGuidance(wm.model, self.action_guidance)
        self.on_frame = None  # called with the batch size after each rollout step (the evaluation's progress)
        self.clip_requested = bool(clip_denoised)
        self.clip_denoised = clip_applies(wm.tokenizer, clip_denoised)
        self.checkpoint = str(checkpoint) if checkpoint is not None else str(wm.weights_file.parent)
        self.device = torch.device(device)
        self.image_size, self.context_size, self.len_traj_pred = wm.image_size, wm.context_size, wm.len_traj_pred

    def identity(self) -> dict:
        cfg = self.wm.config
        return {
            "label": Path(self.checkpoint).name, "checkpoint": self.checkpoint, "checkpoint_kind": self.wm.source,
            "weights_file": str(self.wm.weights_file), "checkpoint_sha256": self.wm.weights_sha256,
            "tokenizer": self.wm.tokenizer.identity(), "image_size": self.image_size,
            "context_size": self.context_size, "len_traj_pred": self.len_traj_pred,
            "objective": cfg.objective.name, "parameterization": cfg.diffusion.parameterization,
            "sampler": self.sampler, "steps": self.steps, "action_guidance": self.action_guidance,
            "sampler_timesteps": sampler_timesteps(self.wm.diffusion, self.steps),
            "pixel_roundtrip": self.update.pixel_roundtrip, "context_noise_t": self.update.noise_t,
            "clip_denoised": self.clip_denoised, "clip_requested": self.clip_requested,
        }

    def _encode(self, x_cond: torch.Tensor, generators: list[torch.Generator]) -> torch.Tensor:
        b, k = x_cond.shape[:2]
        # one generator per sample keeps a stochastic tokenizer's draws independent of batching
        lat = [self.wm.tokenizer.encode(x_cond[i].to(self.device), generator=generators[i]) for i in range(b)]
        return torch.stack(lat)

    def _decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.wm.tokenizer.decode(latents, size=self.image_size).clamp(-1, 1).float().cpu()

    @torch.no_grad()
    def predict_time(self, x_cond, y, rel_t, generators):
        from arforcing.rollout import predict_time

        lat = predict_time(self.model, self.wm.diffusion, self._encode(x_cond, generators), y.to(self.device),
                           rel_t.to(self.device), sampler=self.sampler, steps=self.steps, generator=generators,
                           clip_denoised=self.clip_denoised)
        return self._decode(lat)

    @torch.no_grad()
    def rollout(self, x_cond, actions, rel_t, generators, keep: Sequence[int] | None = None):
        from arforcing.rollout import rollout

        lat = rollout(self.model, self.wm.diffusion, self._encode(x_cond, generators), actions.to(self.device),
                      float(rel_t.reshape(-1)[0]), sampler=self.sampler, steps=self.steps, generator=generators,
                      update=self.update, tokenizer=self.wm.tokenizer,
                      clip_denoised=self.clip_denoised, on_frame=self.on_frame)
        if keep is not None:
            lat = lat[:, list(keep)]
        b, n = lat.shape[:2]
        return self._decode(lat.flatten(0, 1)).unflatten(0, (b, n))
