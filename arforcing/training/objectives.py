"""Training schedules as plug-ins: an `Objective` turns one micro-batch into gradients.

The trainer owns everything else (data, optimizer, EMA, checkpoints, distribution); an objective
only decides *what is supervised and with which context*. It performs its own backward pass(es)
through `StepContext.backward`, so a schedule may call backward once (parallel), once per
autoregressive step (AR Forcing: peak memory independent of L) or, later, alternate generator and
critic updates (Self Forcing keeps its critic and critic optimizer in `state_dict`).

Batches (see arforcing.data.samples):
  parallel:  x_cond (B,K,C,H,W), x_target (B,G,C,H,W), y (B,G,3), rel_t (B,G)
  ar window: x_cond (B,K,C,H,W), x_target (B,L,C,H,W), y (B,L,3), rel_t (B,L)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import torch

from arforcing.config import ObjectiveConfig

Metrics = dict[str, torch.Tensor]


@dataclass
class StepContext:
    """What the trainer lends an objective for one micro-batch.

    generator: per-rank stream (diffusion t and noise), on the training device.
    shared_generator: CPU stream seeded identically on every rank: every draw that decides control
        flow (how many forwards run) comes from it, so collective ops (FSDP all-gathers) line up.
    loss_scale: multiplies every backward (1 / grad_accum).
    autocast_dtype: bf16 on CUDA, None for fp32.
    grad_sync: `grad_sync(enabled)` -> context manager wrapping a forward+backward; disabled means
        gradients accumulate locally (DDP no_sync / FSDP2 requires_gradient_sync(False)).
    last_micro: whether this micro-batch is the last of the optimizer step (gradients sync then).
    tokenizer: for pixel round trips (decode -> clip -> encode).
    """

    generator: torch.Generator
    shared_generator: torch.Generator
    loss_scale: float = 1.0
    autocast_dtype: torch.dtype | None = None
    grad_sync: Callable[[bool], AbstractContextManager] = field(default=lambda enabled: nullcontext())
    last_micro: bool = True
    tokenizer: Any = None

    @property
    def device(self) -> torch.device:
        return self.generator.device

    def autocast(self) -> AbstractContextManager:
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.autocast_dtype)

    def micro_step(self, final: bool) -> AbstractContextManager:
        """Wrap one forward+backward; `final` marks the objective's last backward of the micro-batch."""
        return self.grad_sync(final and self.last_micro)

    def backward(self, loss: torch.Tensor) -> None:
        (loss * self.loss_scale).backward()

    def randint(self, high: int, n: int, low: int = 0) -> torch.Tensor:
        return torch.randint(low, high, (n,), generator=self.generator, device=self.device)

    def randn(self, shape: tuple[int, ...] | torch.Size) -> torch.Tensor:
        return torch.randn(tuple(shape), generator=self.generator, device=self.device)


class Objective(ABC):
    """A training schedule. Subclasses set `name` and `sample_kind` ("parallel" | "ar_window")."""

    name: ClassVar[str]
    sample_kind: ClassVar[str]

    def __init__(self, cfg: ObjectiveConfig):
        self.cfg = cfg

    @abstractmethod
    def step(self, model: torch.nn.Module, diffusion: Any, batch: dict, ctx: StepContext) -> Metrics:
        """Run forwards and backwards for one micro-batch; return detached scalar metrics.

        Must include `loss`, `frames` (supervised target frames) and `samples` (batch items).
        """

    def state_dict(self) -> dict[str, Any]:
        """Objective-owned training state (a critic, its optimizer); checkpointed with the run."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            raise ValueError(f"objective {self.name!r} holds no state but the checkpoint has {sorted(state)}")


OBJECTIVES: dict[str, type[Objective]] = {}


def register_objective(cls: type[Objective]) -> type[Objective]:
    OBJECTIVES[cls.name] = cls
    return cls


def build_objective(cfg: ObjectiveConfig, **kwargs: Any) -> Objective:
    if cfg.name not in OBJECTIVES:
        raise ValueError(f"objective.name = {cfg.name!r}: expected one of {', '.join(sorted(OBJECTIVES))}")
    return OBJECTIVES[cfg.name](cfg, **kwargs)


def _loss_terms(out: dict) -> dict[str, torch.Tensor]:
    terms = {"loss": out["loss"].mean()}
    for key in ("mse", "vb"):
        if key in out:
            terms[key] = out[key].mean()
    return terms


@register_objective
class ParallelObjective(Objective):
    """NWM's schedule: every target is an independent diffusion sample on ground-truth context.

    The G targets of each item are flattened into the batch, each with its own t and noise;
    the loss (mse + vb) is averaged over all B*G targets.
    """

    name = "parallel"
    sample_kind = "parallel"

    def step(self, model, diffusion, batch, ctx):
        x_cond, x_target = batch["x_cond"], batch["x_target"]
        B, G = x_target.shape[:2]
        x0 = x_target.flatten(0, 1)  # (B*G, C, H, W)
        kwargs = {
            "y": batch["y"].flatten(0, 1),
            "x_cond": x_cond.repeat_interleave(G, dim=0),  # item b's context for each of its targets
            "rel_t": batch["rel_t"].flatten(0, 1),
        }
        t = ctx.randint(diffusion.num_timesteps, B * G)
        noise = ctx.randn(x0.shape)
        with ctx.micro_step(final=True):
            with ctx.autocast():
                out = diffusion.training_losses(model, x0, t, model_kwargs=kwargs, noise=noise)
                terms = _loss_terms(out)
            ctx.backward(terms["loss"])
        metrics = {k: v.detach().float() for k, v in terms.items()}
        metrics["frames"] = torch.tensor(float(B * G))
        metrics["samples"] = torch.tensor(float(B))
        return metrics


@register_objective
class ARForcingObjective(Objective):
    """AR Forcing: roll the model forward during training and supervise every step.

    For i = 1..L: draw t, noise the ground-truth latent x*_i, take the standard diffusion loss
    conditioned on the current context c_{i-1}, action y_i and rel_t_i, backpropagate it at once
    (1/L of the mean), then build x̂_i (`context_update`), stop its gradient and set
    c_i = [c_{i-1}[1:], x̂_i]. Because each step's graph is freed by its own backward, peak
    memory does not grow with L; the accumulated gradient equals that of the mean loss over the L
    steps with the contexts held fixed (stop-gradient).

    Context-update sources (cfg.context_update):
      x0_same_t   x̂0 of the training forward itself (the paper; free)
      x0_capped_t x̂0 of an extra no-grad forward on q(x*_i, min(t, t_cap)), same noise: the
                  context is never a high-noise blur
      sampler     a `sampler_steps`-step DDIM sample (eta 0) from fresh noise: what inference feeds
      ground_truth  x*_i itself (teacher forcing on the same windows): the control that separates
                  the effect of self-generated contexts from that of the window-shaped batch
                  (F/L windows of L consecutive targets instead of F independent ones)
    then optionally `pixel_roundtrip` (decode -> clip to [-1,1] -> encode, as NWM's evaluation) and
    `context_noise_max_t` > 0 (noise the generated frame to t_c ~ U{0..max}, 0 = left clean; the model
    receives each context frame's level, 0 for ground truth, through `context_noise_kwarg`).
    """

    name = "ar_forcing"
    sample_kind = "ar_window"
    # the CDiT forward argument carrying the per-context-frame noise levels (B, K)
    context_noise_kwarg = "context_noise_level"

    def draw_len(self, ctx: StepContext) -> int:
        """L for this micro-batch: fixed, or drawn from the choices with the rank-shared stream."""
        choices = self.cfg.len_traj_pred_choices
        if not choices:
            return self.cfg.len_traj_pred
        idx = torch.randint(len(choices), (1,), generator=ctx.shared_generator).item()
        return int(choices[idx])

    def step(self, model, diffusion, batch, ctx):
        x_cond, x_target = batch["x_cond"], batch["x_target"]
        B, K = x_cond.shape[:2]
        L = self.draw_len(ctx)
        if L > x_target.shape[1]:
            raise ValueError(f"ar_forcing: L = {L} but the batch holds {x_target.shape[1]} target frames")
        context = x_cond
        levels = torch.zeros(B, K, dtype=torch.long, device=x_cond.device)
        noisy_context = self.cfg.context_noise_max_t > 0
        sums: dict[str, torch.Tensor] = {}
        metrics: Metrics = {}
        for i in range(L):
            x0 = x_target[:, i]
            kwargs = {"y": batch["y"][:, i], "x_cond": context, "rel_t": batch["rel_t"][:, i]}
            if noisy_context:
                kwargs[self.context_noise_kwarg] = levels
            t = ctx.randint(diffusion.num_timesteps, B)
            noise = ctx.randn(x0.shape)
            with ctx.micro_step(final=i == L - 1):
                with ctx.autocast():
                    out = diffusion.training_losses(model, x0, t, model_kwargs=kwargs, noise=noise)
                    terms = _loss_terms(out)
                ctx.backward(terms["loss"] / L)
            for key, value in terms.items():
                sums[key] = sums.get(key, 0.0) + value.detach().float()
            metrics[f"loss_step_{i + 1:02d}"] = terms["loss"].detach().float()
            # x̂0's own graph branch is not freed by the backward (the loss does not depend on it)
            pred_xstart = out["pred_xstart"].detach()
            del out, terms
            if i == L - 1:
                break  # the last prediction conditions nothing
            new = self._context_frame(model, diffusion, pred_xstart, x0, t, noise, kwargs, ctx)
            if noisy_context:
                t_c = ctx.randint(self.cfg.context_noise_max_t + 1, B)
                noised = diffusion.q_sample(new, t_c, noise=ctx.randn(new.shape))
                new = torch.where((t_c > 0).view(-1, 1, 1, 1), noised, new)  # level 0 = clean, as ground truth
                levels = torch.cat([levels[:, 1:], t_c[:, None]], dim=1)
            # stop-gradient: the next step sees this frame as a fixed observation
            context = torch.cat([context[:, 1:], new.detach().to(context.dtype)[:, None]], dim=1)
        metrics.update({k: v / L for k, v in sums.items()})
        metrics["frames"] = torch.tensor(float(B * L))
        metrics["samples"] = torch.tensor(float(B))
        metrics["len_traj_pred"] = torch.tensor(float(L))
        return metrics

    @torch.no_grad()
    def _context_frame(self, model, diffusion, pred_xstart, x0, t, noise, kwargs, ctx) -> torch.Tensor:
        """x̂ (B,C,H,W) to append, from the configured source; no gradient flows through it."""
        source = self.cfg.context_update
        if source == "x0_same_t":
            new = pred_xstart.detach()
        elif source == "x0_capped_t":
            t_c = t.clamp(max=self.cfg.t_cap)
            x_t = diffusion.q_sample(x0, t_c, noise=noise)
            with ctx.autocast():
                pmv = diffusion.p_mean_variance(model, x_t, t_c, clip_denoised=False, model_kwargs=kwargs)
            new = pmv["pred_xstart"]
        elif source == "sampler":
            z = ctx.randn(x0.shape)
            with ctx.autocast():
                sampler = diffusion.respaced(f"ddim{self.cfg.sampler_steps}")  # cached by the diffusion
                new = sampler.ddim_sample_loop(
                    model, tuple(x0.shape), noise=z, clip_denoised=False, model_kwargs=kwargs,
                    progress=False, generator=ctx.generator,
                )
        elif source == "ground_truth":
            new = x0
        else:
            raise ValueError(f"objective.context_update = {source!r}: expected x0_same_t, x0_capped_t, sampler "
                             "or ground_truth")
        new = new.float()
        if self.cfg.pixel_roundtrip:
            if ctx.tokenizer is None:
                raise ValueError("objective.pixel_roundtrip needs a tokenizer (data.tokenizer)")
            images = ctx.tokenizer.decode(new).clamp(-1.0, 1.0)
            new = ctx.tokenizer.encode(images, generator=ctx.generator)
        return new
