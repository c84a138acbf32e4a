"""The one training loop. The schedule (parallel, AR Forcing, ...) is an `Objective` plugged into it.

Per optimizer step: for each of `grad_accum` micro-batches the objective runs its forwards and
backwards; metrics are averaged over micro-batches and ranks; a non-finite loss or gradient norm
stops the run before the weights change; gradients are clipped; AdamW steps; the EMA follows;
rank 0 logs; every `checkpoint.every` steps (and at the end) a complete checkpoint is written.
Re-running `fit` on the same output directory resumes from `checkpoints/latest` exactly: same
weights, optimizer moments, RNG streams and position in the data order.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_optimizer_state_dict,
)

from arforcing.config import Config, config_to_dict, dump_config
from arforcing.training import checkpoint as ckpt
from arforcing.training import run_dir
from arforcing.training.batches import ResumableBatches
from arforcing.training.distributed import (
    DistEnv, all_reduce_metrics, cleanup, grad_sync, setup_distributed, shard_fsdp, unwrap, wrap_model,
)
from arforcing.training.ema import EMA
from arforcing.training.logging import RunLogger
from arforcing.training.objectives import Objective, StepContext, build_objective
from arforcing.training.visuals import write_visuals
from arforcing.utils.io import atomic_write_text


class NonFiniteLossError(RuntimeError):
    """The loss or gradient norm became NaN/inf; the run stopped before applying the update."""


@dataclass
class TrainResult:
    step: int
    out_dir: Path
    checkpoint: Path | None
    last_metrics: dict[str, float] = field(default_factory=dict)


def lr_at(step: int, lr: float, warmup_steps: int) -> float:
    """Constant learning rate after a linear warm-up over `warmup_steps` optimizer steps."""
    if warmup_steps <= 0:
        return lr
    return lr * min(1.0, (step + 1) / warmup_steps)


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    if precision == "auto":
        precision = "bf16" if device.type == "cuda" else "fp32"
    return torch.bfloat16 if precision == "bf16" else None  # bf16 needs no GradScaler


class Trainer:
    """Train `model` with `diffusion` on `dataset` into `out_dir` as `cfg` says.

    model: an unwrapped module built identically on every rank (DDP/FSDP2 wrapping happens here).
    dataset: map-style; items are dicts of tensors (see objectives); `set_epoch(e)` if it has one.
    tokenizer / encode_frames: with encode_frames the batch holds images `(B,N,3,H,W)` that are
        encoded to latents on the training device; the tokenizer is also used by pixel round trips.
    init_state: {"model": state_dict, "ema": state_dict} applied on a fresh start (not on resume).
    objective: defaults to `build_objective(cfg.objective)`.
    restart / allow_config_change / resume_from: how to treat an existing run directory
        (see `arforcing.training.run_dir`); the directory is locked for the whole run.
    """

    def __init__(self, cfg: Config, model: torch.nn.Module, diffusion: Any, dataset, out_dir: str | Path, *,
                 tokenizer: Any = None, encode_frames: bool = False, init_state: dict | None = None,
                 objective: Objective | None = None, restart: bool = False, allow_config_change: bool = False,
                 resume_from: str = "latest", val_dataset=None):
        self.cfg = cfg
        self.val_dataset = val_dataset  # held-out parallel items for train.eval_every (default: the test split)
        self.model = model
        self.diffusion = diffusion
        self.dataset = dataset
        self.out_dir = Path(out_dir)
        self.tokenizer = tokenizer
        self.encode_frames = encode_frames
        self.init_state = init_state
        self.objective = objective
        self.run_options = {"restart": restart, "allow_config_change": allow_config_change,
                            "resume_from": resume_from}
        self.run_start: run_dir.RunStart | None = None

    def fit(self) -> TrainResult:
        if self.cfg.train.num_threads > 0:
            torch.set_num_threads(self.cfg.train.num_threads)
        env = setup_distributed(self.cfg.train.distributed, self.cfg.train.device)
        try:
            return self._fit(env)
        finally:
            if self.run_start is not None:
                self.run_start.release()
            cleanup(env)

    # -- setup -------------------------------------------------------------------------------
    def setup(self, env: DistEnv) -> None:
        """Place the model, restore or initialise every piece of state (called by `fit`)."""
        cfg = self.cfg
        self.env = env
        self.ckpt_root = self.out_dir / "checkpoints"
        self.config_changes: list[dict] = []
        if env.is_main:  # lock, pick and verify the checkpoint, compare configs: all before any write
            self.run_start = run_dir.start_run(self.out_dir, cfg, **self.run_options)
            for note in self.run_start.notes:
                print(f"arforcing train: {note}", file=sys.stderr)
            self.config_changes = self.run_start.config_changes
            ckpt.clean_partial(self.ckpt_root)
            atomic_write_text(self.out_dir / "config.yaml", dump_config(cfg))
        env.barrier()
        if env.is_main:
            resume, saved = self.run_start.checkpoint, self.run_start.saved
        else:  # the checkpoint rank 0 chose (damaged ones are renamed away by then)
            resume = ckpt.find_resume_checkpoint(self.ckpt_root)
            saved = ckpt.read_checkpoint(resume) if resume is not None else None
        self.resumed_from = resume
        model = self.model.to(env.device)
        if self.tokenizer is not None:
            self.tokenizer.to(env.device)  # on-the-fly encoding and pixel round trips run where the model does
        self.ema = EMA(model, cfg.ema.decay, cfg.ema.warmup)
        self.step = 0
        data_state = {"epoch": 0, "position": 0}
        if saved is not None:
            state = saved["state"]
            if state["world_size"] != env.world_size:
                raise ValueError(
                    f"{resume}: written with {state['world_size']} ranks, resumed with {env.world_size}; "
                    "exact resume needs the same world size (the global batch and RNG streams depend on it)"
                )
            model.load_state_dict(saved["model"])
            self.ema.module.load_state_dict(saved["ema"])
            self.ema.num_updates = int(state["ema_updates"])
            self.step = int(state["step"])
            data_state = {"epoch": int(state["epoch"]), "position": int(state["position"])}
        elif self.init_state is not None:
            model.load_state_dict(self.init_state["model"])
            self.ema.module.load_state_dict(self.init_state["ema"])

        self.wrapped = wrap_model(model, env)
        if env.mode == "fsdp":
            shard_fsdp(self.ema.module)
        self.params = [p for p in self.wrapped.parameters() if p.requires_grad]
        o = cfg.optim
        fused = {"fused": True} if o.fused else {}  # default: torch's choice (for-loop on CPU, foreach on CUDA)
        self.optimizer = torch.optim.AdamW(self.params, lr=o.lr, betas=tuple(o.betas), eps=o.eps,
                                           weight_decay=o.weight_decay, **fused)
        seed = cfg.train.seed
        self.generators = {
            # per-rank stream: diffusion t, noise, tokenizer posterior samples
            "rank": torch.Generator(env.device).manual_seed(seed * env.world_size + env.rank),
            # identical on every rank: draws that decide control flow
            "shared": torch.Generator().manual_seed(seed),
        }
        self.objective = self.objective or build_objective(cfg.objective)
        self.objective.setup(model, self.diffusion, env.device, cfg)
        if saved is not None:
            set_optimizer_state_dict(self.wrapped, self.optimizer, saved["optimizer"], options=self._load_opts())
            ckpt.set_rng_state(self.generators, ckpt.read_rng(resume, env.rank), resume)
            self.objective.load_state_dict(saved["objective"])
        self.batches = ResumableBatches(
            self.dataset, cfg.train.batch_size, seed=seed, rank=env.rank, world_size=env.world_size,
            num_workers=cfg.data.num_workers, **data_state,
        )
        self.ctx = StepContext(
            generator=self.generators["rank"], shared_generator=self.generators["shared"],
            loss_scale=1.0 / o.grad_accum, autocast_dtype=autocast_dtype(cfg.train.precision, env.device),
            grad_sync=partial(grad_sync, self.wrapped), tokenizer=self.tokenizer,
        )
        if cfg.train.compile:
            # in place (nn.Module.compile): the same module object, so state_dict keys, the EMA (copied
            # above, stays eager), DDP/FSDP and every checkpoint stay as they are; compiles on the first step
            self.wrapped.compile()

    def _load_opts(self) -> StateDictOptions:
        return StateDictOptions(full_state_dict=True) if self.env.mode == "fsdp" else StateDictOptions()

    def _save_opts(self) -> StateDictOptions:
        if self.env.mode == "fsdp":
            return StateDictOptions(full_state_dict=True, cpu_offload=True)
        return StateDictOptions()

    # -- loop --------------------------------------------------------------------------------
    def _fit(self, env: DistEnv) -> TrainResult:
        self.setup(env)
        cfg = self.cfg
        logger = RunLogger(self.out_dir, enabled=env.is_main, start_step=self.step, max_steps=cfg.train.max_steps,
                           tensorboard=cfg.log.tensorboard, progress=cfg.log.progress)
        last_ckpt = self.resumed_from
        metrics: dict[str, float] = {}
        validator = None
        if cfg.train.eval_every > 0:
            from arforcing.training.validation import build_validator

            validator = build_validator(self)
        try:
            while self.step < cfg.train.max_steps:
                show = cfg.log.image_every > 0 and (self.step + 1) % cfg.log.image_every == 0
                self.ctx.visuals = {} if show else None
                metrics = self.train_step()
                self.step += 1
                if show and env.is_main and self.ctx.visuals:
                    write_visuals(self.out_dir, self.step, self.ctx.visuals, self.tokenizer, logger.tb)
                self.ctx.visuals = None
                if validator is not None and self.step % cfg.train.eval_every == 0:
                    metrics.update(validator.evaluate(self.wrapped))
                logger.log(self.step, metrics)
                if self.step % cfg.checkpoint.every == 0 or self.step == cfg.train.max_steps:
                    last_ckpt = self.save_checkpoint()
        finally:
            logger.close()
        return TrainResult(step=self.step, out_dir=self.out_dir, checkpoint=last_ckpt, last_metrics=metrics)

    def _prepare(self, batch: dict) -> dict:
        dev = self.env.device
        out = {k: v.to(dev, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        if self.encode_frames:
            for key in ("x_cond", "x_target"):
                frames = out[key]  # (B, N, 3, H, W) images in [-1, 1]
                lat = self.tokenizer.encode(frames.flatten(0, 1), generator=self.generators["rank"])
                out[key] = lat.reshape(*frames.shape[:2], *lat.shape[1:])
        return out

    def train_step(self) -> dict[str, float]:
        """One optimizer step (all micro-batches); returns the step's metrics (after `setup`)."""
        o = self.cfg.optim
        start = time.perf_counter()
        lr = lr_at(self.step, o.lr, o.warmup_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        self.wrapped.train()
        totals: dict[str, torch.Tensor] = {}
        for micro in range(o.grad_accum):
            batch = self._prepare(next(self.batches))
            self.ctx.last_micro = micro == o.grad_accum - 1
            out = self.objective.step(self.wrapped, self.diffusion, batch, self.ctx)
            for key, value in out.items():
                totals[key] = totals.get(key, 0.0) + value.detach().float().cpu()
        local = {k: (v if k in ("frames", "samples") else v / o.grad_accum) for k, v in totals.items()}
        metrics = all_reduce_metrics(local, self.env)
        loss = metrics["loss"]
        if not torch.isfinite(torch.tensor(loss)):
            self._stop(f"non-finite loss ({loss}) at step {self.step + 1}")
        clip = o.grad_clip if o.grad_clip > 0 else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, clip)
        if hasattr(grad_norm, "full_tensor"):  # FSDP2: a DTensor
            grad_norm = grad_norm.full_tensor()
        grad_norm = float(grad_norm)
        if not torch.isfinite(torch.tensor(grad_norm)):
            self._stop(f"non-finite gradient norm ({grad_norm}) at step {self.step + 1} (loss {loss})")
        self.optimizer.step()
        self.ema.update(self.ema_source())
        if self.env.device.type == "cuda":
            torch.cuda.synchronize(self.env.device)
        dt = time.perf_counter() - start
        metrics.update(grad_norm=grad_norm, lr=lr, step_time_s=dt,
                       samples_per_s=metrics["samples"] / dt, frames_per_s=metrics["frames"] / dt,
                       epoch=self.batches.epoch)
        return metrics

    def ema_source(self) -> torch.nn.Module:
        return unwrap(self.wrapped)

    def _stop(self, message: str) -> None:
        last = ckpt.find_resume_checkpoint(self.ckpt_root)
        where = f"the last good checkpoint is {last}" if last else "no checkpoint was written yet"
        print(f"arforcing train: stopping: {message}; {where}", file=sys.stderr)
        raise NonFiniteLossError(f"{message}; weights were not updated; {where}")

    # -- checkpoints -------------------------------------------------------------------------
    def save_checkpoint(self) -> Path | None:
        """Write a complete checkpoint of the current step (collective: call on every rank)."""
        env = self.env
        opts = self._save_opts()
        model_sd = get_model_state_dict(self.wrapped, options=opts)
        ema_sd = get_model_state_dict(self.ema.module, options=opts)
        optim_sd = get_optimizer_state_dict(self.wrapped, self.optimizer, options=opts)
        tmp = ckpt.tmp_dir_for(self.ckpt_root, self.step)
        if env.is_main:
            tmp.mkdir(parents=True, exist_ok=True)
            ckpt.write_checkpoint_files(tmp, {
                "model": model_sd, "ema": ema_sd, "optimizer": optim_sd, "step": self.step,
                "model_config": getattr(unwrap(self.wrapped), "config", None),
                "objective": self.objective.state_dict(), "config_yaml": dump_config(self.cfg),
            })
        env.barrier()
        ckpt.write_rng(tmp, env.rank, ckpt.rng_state(self.generators))
        env.barrier()
        final = None
        if env.is_main:
            state = {"step": self.step, **self.batches.state(), "ema_updates": self.ema.num_updates,
                     "world_size": env.world_size, "objective": self.cfg.objective.name,
                     "config": config_to_dict(self.cfg), "config_changes": self.config_changes}
            final = ckpt.finalize_checkpoint(self.ckpt_root, self.step, state, self.cfg.checkpoint.keep_every)
        env.barrier()
        return final or self.ckpt_root / ckpt.step_dir_name(self.step)
