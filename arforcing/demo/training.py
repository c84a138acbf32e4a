"""Training runs of the demo: the parallel pretraining and the arms forked from it.

Every run is an ordinary `arforcing train` run (its config is also written to
`DIR/configs/<run>.yaml`, so `arforcing train --config DIR/configs/<run>.yaml --out ...` reproduces
it): the profile's base config, then the arm's overlay (`ArmSpec.overrides`).

Matched compute counts every model forward, as the objective declares it
(`Objective.forward_passes`: the gradient ones and the no-grad ones of context sources or scores):
  - every arm supervises the profile's F = batch_size x goals_per_obs frames per optimizer step, so
    its batch is F / (frames per item): F/L windows for AR Forcing or Self Forcing with L steps;
  - an arm whose schedule spends extra no-grad forwards gets proportionally fewer optimizer steps,
    so that every arm does the same number of forwards in all:
        steps = round(fork_steps x F / forwards per step).
An arm may instead be budgeted by its optimizer steps or, for Self Forcing, by its generator updates
(`ArmSpec.budget`); its forwards are recorded beside it and it is left out of the matched set.
Every run's learning-rate warm-up is the same fraction of its own steps (train.warmup_steps /
train.fork_steps for a fork). CPU-seconds are recorded beside the counts (the stage timing of
summary.json).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from arforcing.config import Config, apply_overrides, config_from_dict, dump_config, validate
from arforcing.demo.profiles import ArmSpec, DemoProfile
from arforcing.utils.io import atomic_write_text


def latent_geometry(p: DemoProfile, tokenizer) -> tuple[int, int]:
    """(channels, side) of the latents the model sees."""
    c, h, w = tokenizer.latent_shape(p.tokenizer.image_size)
    if h != w:
        raise ValueError(f"tokenizer {tokenizer.identity()} gives non-square latents {(c, h, w)}")
    return int(c), int(h)


def base_config(p: DemoProfile, *, seed: int, root: Path, latents: Path, tokenizer_path: str,
                latent_shape: tuple[int, int], train_envs: list[str], progress: bool = True) -> dict:
    """The pretraining run as a config mapping: NWM-style parallel supervision at the profile's sizes."""
    channels, side = latent_shape
    t = p.train
    model = dataclasses.asdict(p.model)
    for key, value in (("input_size", side), ("in_channels", channels)):
        if model[key] not in (0, value):
            raise ValueError(f"demo profile {p.name!r}: model.{key} = {model[key]}, but the tokenizer's latents "
                             f"give {value}; leave it 0 (= the tokenizer's latents)")
        model[key] = value
    return {
        "model": model,
        "diffusion": dataclasses.asdict(p.diffusion),
        "data": {"root": str(root), "datasets": list(train_envs), "split": "train",
                 "image_size": p.tokenizer.image_size, "tokenizer": p.tokenizer.name,
                 "tokenizer_path": tokenizer_path, "pixel_resolution": p.tokenizer.resolution or 0,
                 "latent_cache": str(latents), "goals_per_obs": t.goals_per_obs, "min_goal": t.min_goal,
                 "max_goal": t.max_goal, "skip_short": True},
        "objective": {"name": "parallel"},
        "optim": {"lr": t.lr, "warmup_steps": t.warmup_steps, "weight_decay": t.weight_decay,
                  "grad_clip": t.grad_clip},
        "ema": {"decay": t.ema_decay, "warmup": t.ema_warmup},
        "init": {"kind": "scratch"},
        "train": {"seed": int(seed), "batch_size": t.batch_size, "max_steps": t.pretrain_steps, "device": "cpu",
                  "precision": "fp32", "distributed": "none", "num_threads": t.num_threads},
        "checkpoint": {"every": t.checkpoint_every, "keep_every": 0},
        # the image log (what AR Forcing feeds back, Self Forcing's scores) at every checkpoint
        "log": {"tensorboard": False, "progress": progress, "image_every": t.checkpoint_every},
    }


def forward_passes(cfg: Config):
    """`Objective.forward_passes` of the run's schedule (per optimizer step: grad_accum is 1 here)."""
    from arforcing.training.objectives import objective_class

    return objective_class(cfg.objective.name).forward_passes(cfg)


def run_config(p: DemoProfile, *, arm: ArmSpec | None, seed: int, root: Path, latents: Path, tokenizer_path: str,
               latent_shape: tuple[int, int], train_envs: list[str], init_path: str = "", pretrain_path: str = "",
               progress: bool = True) -> Config:
    """The trainer config of the pretraining (`arm=None`) or of one arm, compute-matched.

    init_path: the run the arm forks from (its pretraining, or the arm named by `arm.init`);
    pretrain_path: the seed's pretraining, the teacher of a schedule forked from another arm."""
    import arforcing.training.objectives  # noqa: F401  (registers the schedules an arm's overlay names)

    t = p.train
    source = f"demo profile {p.name!r}, run {arm.name if arm else 'pretrain'}"
    data = base_config(p, seed=seed, root=root, latents=latents, tokenizer_path=tokenizer_path,
                       latent_shape=latent_shape, train_envs=train_envs, progress=progress)
    cfg = apply_overrides(config_from_dict(data, source=source), list(t.trainer_overrides), source=source)
    if arm is None:
        return cfg
    cfg = apply_overrides(cfg, list(arm.overrides), source=f"{source} (ArmSpec.overrides)")
    frames = t.frames_per_step
    cfg.train.batch_size = 1
    per_item = forward_passes(cfg).supervised
    batch = frames / per_item
    if batch != int(batch) or batch < 1:
        raise ValueError(f"{source}: {per_item:g} supervised frames per item do not divide the {frames} frames per "
                         "step (train.batch_size x train.goals_per_obs): compute could not be matched")
    cfg.train.batch_size = int(batch)
    base_steps = t.fork_steps + (t.pretrain_steps if arm.init == "scratch" else 0)
    if arm.budget == "forwards":
        steps = max(1, round(base_steps * frames / forward_passes(cfg).total))
    elif arm.budget == "optimizer_steps":
        steps = base_steps
    else:  # generator_updates: the generator steps on every generator_every-th optimizer step
        every = getattr(cfg.objective, "generator_every", None)
        if every is None:
            raise ValueError(f"{source}: budget generator_updates needs a schedule with objective.generator_every "
                             f"(self_forcing); {cfg.objective.name} has none")
        steps = base_steps * int(every)
    cfg.train.max_steps = steps
    # the warm-up is the same fraction of every run's own steps (warmup_steps / fork_steps, or of
    # pretrain + fork steps from scratch): an arm that pays for extra forwards with fewer steps does
    # not spend a larger share of them warming up
    cfg.optim.warmup_steps = round(t.warmup_steps * steps / base_steps)
    cfg.checkpoint.every = min(t.checkpoint_every, steps)
    cfg.init.kind, cfg.init.path = ("scratch", "") if arm.init == "scratch" else ("ours", init_path)
    if arm.init not in ("pretrain", "scratch") and getattr(cfg.objective, "teacher_init", None) == "":
        # forked from another arm (an ODE-regression warm start): the teacher stays the pretrained model
        cfg.objective.teacher_init = pretrain_path
    validate(cfg, source)
    return cfg


def check_arm_configs(p: DemoProfile) -> None:
    """Assemble every arm's config at placeholder paths and sizes: bad overlays fail before any stage."""
    for arm in p.arms:
        run_config(p, arm=arm, seed=0, root=Path("data"), latents=Path("latents"), tokenizer_path="",
                   latent_shape=(3, p.tokenizer.image_size), train_envs=["world"], init_path="pretrain",
                   pretrain_path="pretrain", progress=False)


def train_run(cfg: Config, run_dir: Path, config_file: Path) -> dict:
    """Train (or resume) one run to `cfg.train.max_steps`; returns what summary.json records."""
    from arforcing.training.build import build_components
    from arforcing.training.logging import read_metrics
    from arforcing.training.objectives import objective_class
    from arforcing.training.trainer import Trainer

    atomic_write_text(config_file, dump_config(cfg))
    components = build_components(cfg)
    result = Trainer(cfg, out_dir=run_dir, **components).fit()
    if result.step != cfg.train.max_steps or result.checkpoint is None:
        raise RuntimeError(f"{run_dir}: training stopped at step {result.step} of {cfg.train.max_steps}")
    records = read_metrics(run_dir / "metrics.jsonl")
    forwards = forward_passes(cfg)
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
        "len_traj_pred": objective_class(cfg.objective.name).horizon(cfg.objective),
        "forward_passes_per_step": {"grad": forwards.grad, "no_grad": forwards.no_grad},
        "forward_passes": forwards.total * result.step,
        "init": cfg.init.kind,
        "median_step_time_s": times[len(times) // 2],
        "train_time_s": round(sum(times), 2),
        "final_loss_mean_last_10pct": sum(tail) / len(tail),
        "checkpoint": str(result.checkpoint),
    }
