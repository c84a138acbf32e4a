"""ODE regression: the warm start Self Forcing gives its generator before DMD.

A frozen teacher (the initial run's EMA weights, like Self Forcing's teacher) integrates the deterministic
DDIM ODE from fresh noise on `teacher_chain`, conditioned on a ground-truth context, action and
rel_t; the points of that trajectory at the generator's few-step timesteps (`sampler_chain`,
trailing4 = 999, 749, 499, 249) and its end point x̂0* are kept, without gradient. The generator
then learns to jump from any of those points to the end in one step:

    k ~ U{0..S-1} per target,   loss = || G_x0(x_{t_k}, t_k) - x̂0* ||^2   (mean over targets)

which is what the `renoise` sampler asks of it (predict x̂0, re-noise, next step). Train it from the
pretrained model (init.kind = ours | nwm), then start `self_forcing` from its checkpoint.

Deviation from Self Forcing's code: its ODE pairs are generated offline by the teacher's own
many-step sampler and stored; here they are integrated online for each batch, on `teacher_chain`
(trailing16 by default on the CPU: 16 no-grad forwards per target), which must contain every
`sampler_chain` timestep so the regressed points lie on the trajectory.

Batch (arforcing.data.samples.ParallelSamples, as `parallel`): x_cond (B,K,C,H,W), x_target
(B,G,C,H,W: only its shape is used), y (B,G,3), rel_t (B,G).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from arforcing.config import ConfigError, ObjectiveConfig
from arforcing.context import condition
from arforcing.training.objectives.base import (
    ForwardCount, Objective, StepContext, checked_chain, copy_with_weights, refuse_fsdp, register_objective,
)
from arforcing.training.objectives.parallel import ParallelObjective


@dataclass
class ODERegressionConfig(ObjectiveConfig):
    name: str = "ode_regression"
    sampler_chain: str = "trailing4"  # the generator's few-step list: the trajectory points regressed from
    teacher_chain: str = "trailing16"  # the teacher's DDIM ODE; must contain every sampler_chain timestep
    teacher_clip: bool = False  # clip the teacher's x̂0 to [-1, 1] inside its DDIM steps

    def validate(self, cfg) -> None:
        steps = cfg.diffusion.diffusion_steps
        chains = {key: checked_chain(self, key, steps) for key in ("sampler_chain", "teacher_chain")}
        missing = sorted(set(chains["sampler_chain"]) - set(chains["teacher_chain"]), reverse=True)
        if missing:
            raise ConfigError(
                f"objective.teacher_chain = {self.teacher_chain!r} (timesteps {chains['teacher_chain']}) lacks "
                f"{missing} of objective.sampler_chain = {self.sampler_chain!r}: the regressed points must lie on "
                "the teacher's trajectory (e.g. trailing4 inside trailing8 or trailing16)")
        refuse_fsdp(self, cfg, "its teacher is")


@register_objective
class ODERegressionObjective(Objective):
    name = "ode_regression"
    Config = ODERegressionConfig

    def __init__(self, cfg: ODERegressionConfig):
        super().__init__(cfg)
        self.teacher: torch.nn.Module | None = None

    # the parallel schedule's samples: targets per context and their offsets from data.goals_per_obs,
    # data.min_goal and data.max_goal (only the targets' shapes are used)
    build_samples = ParallelObjective.build_samples

    @classmethod
    def forward_passes(cls, cfg) -> ForwardCount:
        """Per target: the teacher's chain without gradient, then one generator forward with it."""
        frames = float(cfg.train.batch_size * cfg.data.goals_per_obs)
        teacher = len(checked_chain(cfg.objective, "teacher_chain", cfg.diffusion.diffusion_steps))
        return ForwardCount(grad=frames, no_grad=frames * teacher)

    def setup(self, model, diffusion, device, config) -> None:
        from arforcing.training.build import load_init_state

        state = load_init_state(config, model)
        if state is None:
            raise ConfigError("objective.name = ode_regression needs pretrained weights for its teacher: set "
                              "init.kind = ours or nwm and init.path (init.kind = scratch gives none)")
        # the EMA weights: the pretrained model as it is evaluated (and Self Forcing's teacher, too)
        self.teacher = copy_with_weights(model, state["ema"], device).eval().requires_grad_(False)

    @torch.no_grad()
    def trajectory(self, diffusion, noise: torch.Tensor, kwargs: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(points (S, N, C, H, W) at the sampler_chain timesteps, first to last; the end point x̂0*)."""
        from arforcing.diffusion.respace import chain_timesteps

        wanted = chain_timesteps(diffusion.num_timesteps, self.cfg.sampler_chain)
        chain = diffusion.respaced(self.cfg.teacher_chain)
        timestep_map = chain.timestep_map.tolist()
        seen: dict[int, torch.Tensor] = {}
        x = noise
        for i in range(chain.num_timesteps - 1, -1, -1):  # x holds x_{timestep_map[i]} here
            if timestep_map[i] in wanted:
                seen[timestep_map[i]] = x
            t = torch.full((x.shape[0],), i, dtype=torch.long, device=x.device)
            x = chain.ddim_sample(self.teacher, x, t, clip_denoised=self.cfg.teacher_clip, model_kwargs=kwargs)["sample"]
        return torch.stack([seen[t] for t in wanted]), x

    def step(self, model, diffusion, batch, ctx: StepContext):
        if self.teacher is None:
            raise RuntimeError("ode_regression: setup(...) must build the teacher before step")
        from arforcing.diffusion.respace import chain_timesteps

        x_cond, x_target = batch["x_cond"], batch["x_target"]
        B, G = x_target.shape[:2]
        N = B * G
        inputs = (x_cond.repeat_interleave(G, dim=0), batch["y"].flatten(0, 1), batch["rel_t"].flatten(0, 1))
        noise = ctx.randn(x_target.flatten(0, 1).shape)
        points, end = self.trajectory(diffusion, noise, {"cond": condition(self.teacher, *inputs)})
        timesteps = torch.tensor(chain_timesteps(diffusion.num_timesteps, self.cfg.sampler_chain), device=noise.device)
        k = ctx.randint(len(timesteps), N)
        x_k, t_k = points[k, torch.arange(N, device=noise.device)], timesteps[k]
        with ctx.micro_step(final=True):
            with ctx.autocast():
                kwargs = {"cond": condition(model, *inputs)}
                pred = diffusion.p_mean_variance(model, x_k, t_k, clip_denoised=False, model_kwargs=kwargs)["pred_xstart"]
            per_target = ((pred.float() - end.float()) ** 2).flatten(1).mean(1)
            loss = per_target.mean()
            ctx.backward(loss)
        ctx.add_visual("teacher ODE end point", end)
        ctx.add_visual("generator one-step x0", pred)
        metrics = {"loss": loss.detach().float(), "mse": loss.detach().float(),
                   "ode_t": t_k.float().mean(), "frames": torch.tensor(float(N)), "samples": torch.tensor(float(B))}
        for j, t in enumerate(timesteps.tolist()):  # the error from each point (NaN-free: 0 when not drawn)
            chosen = k == j
            metrics[f"ode_mse_t{t:03d}"] = (per_target[chosen].detach().sum() / chosen.sum().clamp(min=1)).float()
        return metrics
