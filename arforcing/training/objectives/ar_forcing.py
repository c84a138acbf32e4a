"""AR Forcing: roll the model forward during training and supervise every step.

For i = 1..L: draw t, noise the ground-truth latent x*_i, take the standard diffusion loss
conditioned on the current context window c_{i-1}, action y_i and rel_t_i, backpropagate it at
once (1/L of the mean), then build x̂_i from `context_source`, pass it through the shared
`arforcing.context.ContextUpdate` (pixel round trip, context noise) and push it, detached, into
the window: c_i = [c_{i-1}[1:], x̂_i]. Because each step's graph is freed by its own backward,
peak memory does not grow with L; the accumulated gradient equals that of the mean loss over the
L steps with the contexts held fixed (stop-gradient).

Context sources (`context_source`):
  x0_same_t     x̂0 of the training forward itself (the paper; free)
  x0_capped_t   x̂0 of an extra no-grad forward on q(x*_i, min(t, t_cap)), same noise: the
                context is never a high-noise blur
  sampler       a sample of the `sampler_chain` chain (DDIM, eta 0) from fresh noise, clipped
                inside every step when `sampler_clip` (as the evaluation does): what inference feeds
  ground_truth  x*_i itself (teacher forcing on the same windows): the control that separates the
                effect of self-generated contexts from that of the window-shaped batch

Batch (arforcing.data.samples.ARWindowSamples): x_cond (B,K,C,H,W), x_target (B,L,C,H,W),
y (B,L,3), rel_t (B,L).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from arforcing.config import ConfigError, ObjectiveConfig
from arforcing.context import ContextUpdate, ContextWindow
from arforcing.training.objectives.base import (
    ForwardCount, Objective, StepContext, checked_chain, loss_terms, register_objective,
)

CONTEXT_SOURCES = ("x0_same_t", "x0_capped_t", "sampler", "ground_truth")


@dataclass
class ARForcingConfig(ObjectiveConfig):
    name: str = "ar_forcing"
    len_traj_pred: int = 16  # L autoregressive steps per sample (the window length loaded)
    # when non-empty, L is drawn from these per optimizer step (same draw on every rank)
    len_traj_pred_choices: list[int] = field(default_factory=list)
    context_source: str = field(default="x0_same_t", metadata={"choices": CONTEXT_SOURCES})
    t_cap: int = 150  # x0_capped_t: the extra no-grad forward runs at min(t, t_cap)
    sampler_chain: str = "trailing4"  # sampler: the respaced chain (the evaluation's --steps vocabulary)
    sampler_clip: bool = False  # sampler: clip x̂0 to [-1, 1] inside every step (the evaluation's --clip)
    pixel_roundtrip: bool = False  # decode -> clip -> encode each generated frame (arforcing.context)
    context_noise_max_t: int = 0  # > 0: noise generated context frames at t_c ~ U{0..max}

    def validate(self, cfg) -> None:
        if self.len_traj_pred < 1:
            raise ConfigError(f"objective.len_traj_pred = {self.len_traj_pred}: expected a positive integer")
        for L in self.len_traj_pred_choices:
            if not 1 <= L <= self.len_traj_pred:
                raise ConfigError(
                    f"objective.len_traj_pred_choices contains {L}: expected values in "
                    f"1..objective.len_traj_pred ({self.len_traj_pred}), the window length loaded"
                )
        if self.context_noise_max_t < 0:
            raise ConfigError(f"objective.context_noise_max_t = {self.context_noise_max_t}: expected >= 0")
        if self.context_noise_max_t > 0 and not cfg.model.context_noise_embed:
            raise ConfigError(
                "objective.context_noise_max_t > 0 needs model.context_noise_embed = true "
                "(the model must be told each context frame's noise level)"
            )
        if self.context_source == "sampler":
            checked_chain(self, "sampler_chain", cfg.diffusion.diffusion_steps)
        if self.sampler_clip and cfg.data.tokenizer != "pixel":
            raise ConfigError(f"objective.sampler_clip clips x̂0 to [-1, 1], where only pixel latents live; "
                              f"data.tokenizer = {cfg.data.tokenizer!r} has unbounded latents (leave it false)")


@register_objective
class ARForcingObjective(Objective):
    name = "ar_forcing"
    Config = ARForcingConfig

    @classmethod
    def build_samples(cls, cfg, source, spec, names, common):
        from arforcing.data.samples import ARWindowSamples

        return ARWindowSamples(source, spec, names, len_traj_pred=cfg.objective.len_traj_pred, **common)

    @classmethod
    def horizon(cls, cfg: ARForcingConfig) -> int:
        return max([cfg.len_traj_pred, *cfg.len_traj_pred_choices])

    @classmethod
    def forward_passes(cls, cfg) -> ForwardCount:
        """Expected forwards per micro-batch (L averaged over its choices when drawn)."""
        o = cfg.objective
        lengths = o.len_traj_pred_choices or [o.len_traj_pred]
        mean_l = sum(lengths) / len(lengths)
        b = cfg.train.batch_size
        updates = b * (mean_l - 1)  # the last step's prediction conditions nothing
        extra = {"x0_capped_t": updates, "sampler": updates * _chain_length(cfg, o.sampler_chain)}
        return ForwardCount(grad=b * mean_l, no_grad=float(extra.get(o.context_source, 0.0)))

    def draw_len(self, ctx: StepContext) -> int:
        """L for this micro-batch: fixed, or drawn from the choices with the rank-shared stream."""
        choices = self.cfg.len_traj_pred_choices
        if not choices:
            return self.cfg.len_traj_pred
        idx = torch.randint(len(choices), (1,), generator=ctx.shared_generator).item()
        return int(choices[idx])

    def step(self, model, diffusion, batch, ctx):
        x_cond, x_target = batch["x_cond"], batch["x_target"]
        B = x_cond.shape[0]
        L = self.draw_len(ctx)
        if L > x_target.shape[1]:
            raise ValueError(f"ar_forcing: L = {L} but the batch holds {x_target.shape[1]} target frames")
        noisy_context = self.cfg.context_noise_max_t > 0
        window = ContextWindow.ground_truth(x_cond, noise_levels=noisy_context)
        update = ContextUpdate(pixel_roundtrip=self.cfg.pixel_roundtrip)
        if self.cfg.pixel_roundtrip and ctx.tokenizer is None:
            raise ValueError("objective.pixel_roundtrip needs a tokenizer (data.tokenizer)")
        sums: dict[str, torch.Tensor] = {}
        metrics = {}
        for i in range(L):
            x0 = x_target[:, i]
            t = ctx.randint(diffusion.num_timesteps, B)
            noise = ctx.randn(x0.shape)
            with ctx.micro_step(final=i == L - 1):
                with ctx.autocast():
                    # built once: the training forward and the context frame's sampler share it
                    kwargs = {"cond": window.condition(model, batch["y"][:, i], batch["rel_t"][:, i])}
                    out = diffusion.training_losses(model, x0, t, model_kwargs=kwargs, noise=noise)
                    terms = loss_terms(out)
                ctx.backward(terms["loss"] / L)
            for key, value in terms.items():
                sums[key] = sums.get(key, 0.0) + value.detach().float()
            metrics[f"loss_step_{i + 1:02d}"] = terms["loss"].detach().float()
            # x̂0's own graph branch is not freed by the backward (the loss does not depend on it)
            pred_xstart = out["pred_xstart"].detach()
            del out, terms
            if i == L - 1:
                break  # the last prediction conditions nothing
            new = self._context_frame(model, diffusion, pred_xstart, x0, t, noise, kwargs, ctx).float()
            levels = (lambda: ctx.randint(self.cfg.context_noise_max_t + 1, B)) if noisy_context else None
            new, levels, clean = update.apply(new, tokenizer=ctx.tokenizer, diffusion=diffusion,
                                              generator=ctx.generator, levels=levels)
            ctx.add_visual("target", x0)
            ctx.add_visual(f"context fed back ({self.cfg.context_source})", new)
            window = window.push(new, levels, clean)  # stop-gradient: the next step sees a fixed observation
        metrics.update({k: v / L for k, v in sums.items()})
        metrics["frames"] = torch.tensor(float(B * L))
        metrics["samples"] = torch.tensor(float(B))
        metrics["len_traj_pred"] = torch.tensor(float(L))
        return metrics

    @torch.no_grad()
    def _context_frame(self, model, diffusion, pred_xstart, x0, t, noise, kwargs, ctx) -> torch.Tensor:
        """x̂ (B,C,H,W) from the configured source; no gradient flows through it."""
        source = self.cfg.context_source
        if source == "x0_same_t":
            return pred_xstart
        if source == "x0_capped_t":
            t_c = t.clamp(max=self.cfg.t_cap)
            x_t = diffusion.q_sample(x0, t_c, noise=noise)
            with ctx.autocast():
                pmv = diffusion.p_mean_variance(model, x_t, t_c, clip_denoised=False, model_kwargs=kwargs)
            return pmv["pred_xstart"]
        if source == "sampler":
            z = ctx.randn(x0.shape)
            with ctx.autocast():
                chain = diffusion.respaced(self.cfg.sampler_chain)  # cached by the diffusion
                return chain.ddim_sample_loop(model, tuple(x0.shape), noise=z, clip_denoised=self.cfg.sampler_clip,
                                              model_kwargs=kwargs, progress=False, generator=ctx.generator)
        if source == "ground_truth":
            return x0
        raise ValueError(f"objective.context_source = {source!r}: expected one of {', '.join(CONTEXT_SOURCES)}")


def _chain_length(cfg, chain: str) -> int:
    from arforcing.diffusion.respace import space_timesteps

    return len(space_timesteps(cfg.diffusion.diffusion_steps, chain))
