"""Training runs of the demo: the parallel pretraining and the arms forked from it.

Every run is an ordinary `arforcing train` run (its config is also written to
`DIR/configs/<run>.yaml`, so `arforcing train --config DIR/configs/<run>.yaml --out ...` reproduces
it). Matched compute: every arm does the same number of optimizer steps, each supervising the
same number of target frames with one forward-backward per frame:
  parallel:    batch_size observations x goals_per_obs targets  = F frames per step
  ar_forcing:  F / L windows x L autoregressive steps            = F frames per step
The extra no-grad forwards some context-update sources need (x0_capped_t: one per AR step but
the last; sampler: sampler_steps per AR step but the last) are counted and reported separately.
"""

from __future__ import annotations

from pathlib import Path

from arforcing.config import Config, apply_overrides, config_from_dict, dump_config
from arforcing.demo.profiles import ArmSpec, DemoProfile, ar_batch_size
from arforcing.utils.io import atomic_write_text


def latent_geometry(p: DemoProfile, tokenizer) -> tuple[int, int]:
    """(channels, side) of the latents the model sees."""
    c, h, w = tokenizer.latent_shape(p.tokenizer.image_size)
    if h != w:
        raise ValueError(f"tokenizer {tokenizer.identity()} gives non-square latents {(c, h, w)}")
    return int(c), int(h)


def run_config(p: DemoProfile, *, arm: ArmSpec | None, seed: int, root: Path, latents: Path, tokenizer_path: str,
               latent_shape: tuple[int, int], train_envs: list[str], init_path: str = "",
               progress: bool = True) -> Config:
    """The trainer config of the pretraining (`arm=None`) or of one arm."""
    channels, side = latent_shape
    t = p.train
    objective = arm.objective if arm else "parallel"
    if arm is None:
        steps, batch = t.pretrain_steps, t.batch_size
    elif arm.init == "scratch":
        steps = t.pretrain_steps + t.fork_steps  # the whole compute of the pretrained arms
        batch = ar_batch_size(p, arm) if objective == "ar_forcing" else t.batch_size
    else:
        steps = t.fork_steps
        batch = ar_batch_size(p, arm) if objective == "ar_forcing" else t.batch_size
    init = {"kind": "ours", "path": init_path} if arm is not None and arm.init == "pretrain" else {"kind": "scratch"}
    ctx_noise = arm.context_noise_max_t if arm else 0
    data = {
        "model": {"name": p.model.name, "input_size": side, "in_channels": channels,
                  "context_size": p.model.context_size, "learn_sigma": p.model.learn_sigma,
                  "x0_residual": p.model.x0_residual, "context_noise_embed": ctx_noise > 0},
        "diffusion": {"diffusion_steps": p.model.diffusion_steps, "noise_schedule": p.model.noise_schedule,
                      "parameterization": p.model.parameterization},
        "data": {"root": str(root), "datasets": list(train_envs), "split": "train",
                 "image_size": p.tokenizer.image_size, "tokenizer": p.tokenizer.name,
                 "tokenizer_path": tokenizer_path, "pixel_resolution": p.tokenizer.resolution or 0,
                 "latent_cache": str(latents), "goals_per_obs": t.goals_per_obs, "min_goal": t.min_goal,
                 "max_goal": t.max_goal, "skip_short": True},
        "objective": {"name": objective, "len_traj_pred": arm.len_traj_pred if arm else 1,
                      "context_update": arm.context_update if arm else "x0_same_t",
                      "t_cap": arm.t_cap if arm else 150, "sampler_steps": arm.sampler_steps if arm else 4,
                      "pixel_roundtrip": arm.pixel_roundtrip if arm else False,
                      "context_noise_max_t": ctx_noise},
        "optim": {"lr": t.lr, "warmup_steps": t.warmup_steps, "weight_decay": t.weight_decay,
                  "grad_clip": t.grad_clip},
        "ema": {"decay": t.ema_decay, "warmup": t.ema_warmup},
        "init": init,
        "train": {"seed": int(seed), "batch_size": batch, "max_steps": steps, "device": "cpu",
                  "precision": "fp32", "distributed": "none", "num_threads": t.num_threads},
        "checkpoint": {"every": min(t.checkpoint_every, steps), "keep_every": 0},
        "log": {"tensorboard": False, "progress": progress},
    }
    source = f"demo profile {p.name!r}, run {arm.name if arm else 'pretrain'}"
    return apply_overrides(config_from_dict(data, source=source), list(t.trainer_overrides), source=source)


def extra_forwards_per_step(p: DemoProfile, arm: ArmSpec | None) -> int:
    """No-grad model forwards (in frames) per optimizer step beyond the supervised ones."""
    if arm is None or arm.objective != "ar_forcing":
        return 0
    windows, steps_with_update = ar_batch_size(p, arm), arm.len_traj_pred - 1
    if arm.context_update == "x0_capped_t":
        return windows * steps_with_update
    if arm.context_update == "sampler":
        return windows * steps_with_update * arm.sampler_steps
    return 0


def train_run(cfg: Config, run_dir: Path, config_file: Path) -> dict:
    """Train (or resume) one run to `cfg.train.max_steps`; returns what summary.json records."""
    from arforcing.training.build import build_components
    from arforcing.training.logging import read_metrics
    from arforcing.training.trainer import Trainer

    atomic_write_text(config_file, dump_config(cfg))
    components = build_components(cfg)
    result = Trainer(cfg, out_dir=run_dir, **components).fit()
    if result.step != cfg.train.max_steps or result.checkpoint is None:
        raise RuntimeError(f"{run_dir}: training stopped at step {result.step} of {cfg.train.max_steps}")
    records = read_metrics(run_dir / "metrics.jsonl")
    frames = [r["frames"] for r in records]
    times = sorted(r["step_time_s"] for r in records)
    losses = [r["loss"] for r in records]
    tail = losses[-max(1, len(losses) // 10):]
    return {
        "optimizer_steps": result.step,
        "supervised_frames": int(sum(frames)),
        "frames_per_step": float(sum(frames) / len(frames)),
        "batch_size": cfg.train.batch_size,
        "objective": cfg.objective.name,
        "len_traj_pred": cfg.objective.len_traj_pred if cfg.objective.name == "ar_forcing" else None,
        "init": cfg.init.kind,
        "median_step_time_s": times[len(times) // 2],
        "train_time_s": round(sum(times), 2),
        "final_loss_mean_last_10pct": sum(tail) / len(tail),
        "checkpoint": str(result.checkpoint),
    }
