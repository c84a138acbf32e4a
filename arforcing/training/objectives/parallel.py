"""NWM's parallel supervision: every target is an independent diffusion sample on ground-truth context.

Batch (arforcing.data.samples.ParallelSamples): x_cond (B,K,C,H,W), x_target (B,G,C,H,W),
y (B,G,3), rel_t (B,G). With `data.goals_per_obs = 1` and offsets [1, 1] this is next-frame
teacher forcing; with NWM's 4 goals at offsets over a wide window it is NWM's schedule.
"""

from __future__ import annotations

import torch

from arforcing.config import ParallelConfig
from arforcing.context import condition
from arforcing.training.objectives.base import ForwardCount, Objective, loss_terms, register_objective


@register_objective
class ParallelObjective(Objective):
    """The G targets of each item are flattened into the batch, each with its own t and noise;
    the loss (mse + vb) is averaged over all B*G targets."""

    name = "parallel"
    Config = ParallelConfig

    @classmethod
    def build_samples(cls, cfg, source, spec, names, common):
        from arforcing.data.samples import ParallelSamples

        d = cfg.data
        return ParallelSamples(source, spec, names, goals_per_obs=d.goals_per_obs, min_dist=d.min_goal,
                               max_dist=d.max_goal, len_traj_pred=max(d.max_goal, 0),
                               next_frame_share=d.next_frame_share, **common)

    @classmethod
    def forward_passes(cls, cfg) -> ForwardCount:
        return ForwardCount(grad=float(cfg.train.batch_size * cfg.data.goals_per_obs))

    def step(self, model, diffusion, batch, ctx):
        x_cond, x_target = batch["x_cond"], batch["x_target"]
        B, G = x_target.shape[:2]
        x0 = x_target.flatten(0, 1)  # (B*G, C, H, W)
        t = ctx.randint(diffusion.num_timesteps, B * G)
        noise = ctx.randn(x0.shape)
        with ctx.micro_step(final=True):
            with ctx.autocast():
                # item b's context for each of its G targets
                cond = condition(model, x_cond.repeat_interleave(G, dim=0), batch["y"].flatten(0, 1),
                                 batch["rel_t"].flatten(0, 1))
                out = diffusion.training_losses(model, x0, t, model_kwargs={"cond": cond}, noise=noise)
                terms = loss_terms(out)
            ctx.backward(terms["loss"])
        metrics = {k: v.detach().float() for k, v in terms.items()}
        metrics["frames"] = torch.tensor(float(B * G))
        metrics["samples"] = torch.tensor(float(B))
        return metrics
