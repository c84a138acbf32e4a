"""Train (or resume) a GNM / NoMaD policy: `train_policy(cfg, out_dir)`, `arforcing policy train`.

Losses (the published ones):
- GNM: alpha * 1e-2 * MSE(distance) + (1 - alpha) * masked MSE(waypoints), alpha = 0.5.
- NoMaD: the goal is hidden with probability `goal_mask_prob`; alpha * MSE(distance) (visible
  goals only) + (1 - alpha) * masked MSE(noise) of a DDPM step on the normalised displacements,
  alpha = 1e-4.
"masked" = mean over the samples with action_mask = 1 (see `arforcing.policies.data`).

The run uses the world-model trainer's machinery: checkpoints in its layout
(`arforcing.training.checkpoint`: model / EMA / optimizer / RNG, `latest`, atomic), the EMA
(`training.ema`; BatchNorm statistics are copied, not averaged), the resumable batch order
(`training.batches`) and the logger (`training.logging`: metrics.jsonl, optional TensorBoard,
a progress bar). Every checkpoint directory is also a policy directory (`config.json`), so
`load_policy(RUN)` evaluates the latest EMA weights. Re-running on the same directory resumes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict, set_optimizer_state_dict

from arforcing.policies.checkpoint import write_policy_config
from arforcing.policies.gnm import imagenet_normalize
from arforcing.policies.registry import PolicyConfig, build_policy, get_policy_config
from arforcing.policies.train_config import PUBLISHED_LOSS, PolicyTrainConfig, dump_policy_train_config
from arforcing.training import checkpoint as ckpt
from arforcing.training.batches import ResumableBatches
from arforcing.training.ema import EMA
from arforcing.training.logging import RunLogger
from arforcing.utils.io import atomic_write_text


@dataclass
class PolicyTrainResult:
    step: int
    out_dir: Path
    checkpoint: Path | None
    last_metrics: dict[str, float] = field(default_factory=dict)


def lr_at(step: int, cfg: PolicyTrainConfig) -> float:
    """Linear warm-up, then constant or cosine decay to 0 at max_steps."""
    o, n = cfg.optim, cfg.train.max_steps
    if o.warmup_steps > 0 and step < o.warmup_steps:
        return o.lr * (step + 1) / o.warmup_steps
    if o.schedule == "cosine":
        progress = (step - o.warmup_steps) / max(1, n - o.warmup_steps)
        return o.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return o.lr


def loss_settings(cfg: PolicyTrainConfig, kind: str) -> tuple[float, int, int]:
    alpha, (lo, hi) = PUBLISHED_LOSS[kind]
    l = cfg.loss
    return (l.alpha if l.alpha >= 0 else alpha, l.min_action if l.min_action >= 0 else lo,
            l.max_action if l.max_action >= 0 else hi)


def build_policy_dataset(cfg: PolicyTrainConfig, pcfg: PolicyConfig):
    """The concatenated `PolicySamples` of every `data.datasets` entry's `data.split`."""
    from arforcing.data.format import DatasetPaths, read_split
    from arforcing.data.registry import get_dataset
    from arforcing.data.samples import ConcatSamples
    from arforcing.policies.data import PolicyFrames, PolicySamples

    d = cfg.data
    if not d.datasets:
        raise ValueError("data.datasets is empty: name at least one dataset under data.root")
    _, lo, hi = loss_settings(cfg, pcfg.kind)
    bounds = (pcfg.action_min, pcfg.action_max) if pcfg.kind == "nomad" else None
    parts = []
    for name in d.datasets:
        paths = DatasetPaths(d.root, name, splits=d.splits or None)
        frames = PolicyFrames(paths, pcfg.image_width, pcfg.image_height, d.cache_frames)
        parts.append(PolicySamples(frames, get_dataset(name, d.root), read_split(paths.split_file(d.split)),
                                   kind=pcfg.kind, context_size=pcfg.context_size, len_traj_pred=pcfg.len_traj_pred,
                                   max_dist=d.max_dist, min_action=lo, max_action=hi,
                                   negative_mining=d.negative_mining, seed=cfg.train.seed, action_bounds=bounds))
    return parts[0] if len(parts) == 1 else ConcatSamples(parts)


def _masked_mean(per_sample: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The published reduction: mean(loss * mask) / (mean(mask) + 1e-2)."""
    return (per_sample * mask).mean() / (mask.mean() + 1e-2)


def policy_loss(model, batch: dict, pcfg: PolicyConfig, alpha: float, goal_mask_prob: float,
                generator: torch.Generator) -> dict[str, torch.Tensor]:
    """{"loss", "dist_loss", "action_loss"} of one batch (see the module docstring)."""
    obs, goal = imagenet_normalize(batch["obs"]), imagenet_normalize(batch["goal"])
    dist, mask, target = batch["distance"], batch["action_mask"], batch["actions"]
    if pcfg.kind == "gnm":
        dist_pred, act = model(obs, goal)
        dist_loss = F.mse_loss(dist_pred.squeeze(-1), dist)
        action_loss = _masked_mean(F.mse_loss(act, target, reduction="none").flatten(1).mean(1), mask)
        return {"loss": alpha * 1e-2 * dist_loss + (1 - alpha) * action_loss, "dist_loss": dist_loss,
                "action_loss": action_loss}
    b, dev = obs.shape[0], obs.device
    hide = (torch.rand(b, generator=generator, device=generator.device) < goal_mask_prob).float().to(dev)
    cond = model.encode(obs, goal, hide)
    dist_err = (model.dist_pred_net(cond).squeeze(-1) - dist) ** 2
    dist_loss = (dist_err * (1 - hide)).mean() / ((1 - hide).mean() + 1e-2)
    noise = torch.randn(target.shape, generator=generator, device=generator.device).to(dev)
    t = torch.randint(0, pcfg.diffusion_steps, (b,), generator=generator, device=generator.device).to(dev)
    eps = model.noise_pred_net(model.scheduler.add_noise(target, noise, t), t, cond)
    action_loss = _masked_mean(F.mse_loss(eps, noise, reduction="none").flatten(1).mean(1), mask)
    return {"loss": alpha * dist_loss + (1 - alpha) * action_loss, "dist_loss": dist_loss, "action_loss": action_loss}


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("train.device = cuda, but no CUDA device is available here")
    return torch.device(name)


def train_policy(cfg: PolicyTrainConfig, out_dir: str | Path, dataset=None) -> PolicyTrainResult:
    """Train `cfg` into `out_dir` (resuming from its latest checkpoint); `dataset` overrides `cfg.data`."""
    out = Path(out_dir)
    ckpt_root = out / "checkpoints"
    pcfg = get_policy_config(cfg.policy.size, **cfg.policy.fields)
    alpha, _, _ = loss_settings(cfg, pcfg.kind)
    if cfg.train.num_threads > 0:
        torch.set_num_threads(cfg.train.num_threads)
    device = _device(cfg.train.device)
    dataset = dataset if dataset is not None else build_policy_dataset(cfg, pcfg)
    ckpt.clean_partial(ckpt_root)
    resume = ckpt.find_resume_checkpoint(ckpt_root)
    atomic_write_text(out / "config.yaml", dump_policy_train_config(cfg))

    model = build_policy(pcfg, seed=cfg.train.seed).to(device)
    ema = EMA(model, cfg.ema.decay, cfg.ema.warmup)
    o = cfg.optim
    opt_cls = torch.optim.AdamW if o.optimizer == "adamw" else torch.optim.Adam
    optimizer = opt_cls(model.parameters(), lr=o.lr, betas=tuple(o.betas), weight_decay=o.weight_decay)
    generators = {"rank": torch.Generator(device).manual_seed(cfg.train.seed)}
    step, data_state = 0, {"epoch": 0, "position": 0}
    if resume is not None:
        saved = ckpt.read_checkpoint(resume)
        state = saved["state"]
        if state.get("policy") != pcfg.to_dict():
            raise ValueError(f"{resume}: written for a different policy architecture; use another --out "
                             "directory or the config that wrote it")
        model.load_state_dict(saved["model"])
        ema.module.load_state_dict(saved["ema"])
        ema.num_updates = int(state["ema_updates"])
        set_optimizer_state_dict(model, optimizer, saved["optimizer"])
        ckpt.set_rng_state(generators, ckpt.read_rng(resume, 0), resume)
        step, data_state = int(state["step"]), {"epoch": int(state["epoch"]), "position": int(state["position"])}
    batches = ResumableBatches(dataset, cfg.train.batch_size, seed=cfg.train.seed,
                               num_workers=cfg.data.num_workers, **data_state)
    logger = RunLogger(out, enabled=True, start_step=step, max_steps=cfg.train.max_steps,
                       tensorboard=cfg.log.tensorboard, progress=cfg.log.progress)
    last, metrics = resume, {}

    def save() -> Path:
        tmp = ckpt.tmp_dir_for(ckpt_root, step)
        tmp.mkdir(parents=True, exist_ok=True)
        ckpt.write_checkpoint_files(tmp, {
            "model": model.state_dict(), "ema": ema.module.state_dict(), "step": step, "model_config": None,
            "optimizer": get_optimizer_state_dict(model, optimizer), "objective": None,
            "config_yaml": dump_policy_train_config(cfg)})
        write_policy_config(tmp, pcfg, metadata={"step": step})  # makes the step dir a policy dir
        ckpt.write_rng(tmp, 0, ckpt.rng_state(generators))
        state = {"step": step, **batches.state(), "ema_updates": ema.num_updates, "world_size": 1,
                 "policy": pcfg.to_dict(), "config": cfg.to_dict()}
        return ckpt.finalize_checkpoint(ckpt_root, step, state, cfg.checkpoint.keep_every)

    try:
        while step < cfg.train.max_steps:
            start = time.perf_counter()
            lr = lr_at(step, cfg)
            for group in optimizer.param_groups:
                group["lr"] = lr
            model.train()
            batch = {k: v.to(device) for k, v in next(batches).items()}
            losses = policy_loss(model, batch, pcfg, alpha, cfg.loss.goal_mask_prob, generators["rank"])
            if not torch.isfinite(losses["loss"]):
                raise FloatingPointError(f"non-finite policy loss at step {step + 1}; the last good checkpoint "
                                         f"is {ckpt.find_resume_checkpoint(ckpt_root)}")
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            clip = o.grad_clip if o.grad_clip > 0 else float("inf")
            grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), clip))
            optimizer.step()
            ema.update(model)
            with torch.no_grad():  # BatchNorm running statistics follow the model (they are not averaged)
                for e, b in zip(ema.module.buffers(), model.buffers()):
                    e.copy_(b)
            step += 1
            dt = time.perf_counter() - start
            n = batch["obs"].shape[0]
            metrics = {k: float(v.detach()) for k, v in losses.items()}
            metrics.update(grad_norm=grad_norm, lr=lr, step_time_s=dt, samples_per_s=n / dt, epoch=batches.epoch,
                           action_fraction=float(batch["action_mask"].mean()))
            logger.log(step, metrics)
            if step % cfg.checkpoint.every == 0 or step == cfg.train.max_steps:
                last = save()
    finally:
        logger.close()
    return PolicyTrainResult(step=step, out_dir=out, checkpoint=last, last_metrics=metrics)
