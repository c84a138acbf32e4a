"""Self Forcing (Huang et al. 2025): the generator rolls itself out and is trained by DMD.

Three networks: the generator G (the trained model, initialised from the pretrained weights), the
teacher T (the pretrained model, frozen: eval mode, no gradients, in no optimiser) and the critic
F (a trainable copy of the pretrained model with its own AdamW). Per micro-batch:

  1. one exit step s ~ U{0..S-1} is drawn from the rank-shared stream (same s on every frame and rank);
  2. for frame i = 1..L, G samples x_i with the few-step `renoise` sampler on `sampler_chain`
     (trailing4 = original timesteps 999, 749, 499, 249) from fresh noise, conditioned on the
     window c_{i-1}, action y_i and rel_t_i, stopping at step s: steps before s run without
     gradient, step s runs with gradient (on generator steps) and its x̂0 is x_i;
  3. generator steps: t ~ U{t_min..t_max}, x_t = q(x_i, t); real = T's x̂0 and fake = F's x̂0 at
     (x_t, t) on the same detached context, in fp32; grad = (fake - real) / mean|x_i - real| per
     frame (`dmd.py`), and the DMD loss is backpropagated into G at once (1/L of the mean);
  4. every step: the critic's diffusion loss (mse + vb, as the model was trained) on x_i.detach()
     at t_c ~ U{t_min..t_max}, backpropagated into F (1/L of the mean);
  5. x_i enters the window detached: c_i = [c_{i-1}[1:], x_i].

The critic steps its optimiser once per optimizer step (after the last micro-batch), with its
gradients all-reduced across DDP ranks here (the trainer wraps only G). G updates on every
`generator_every`-th optimizer step (phase 0, N, 2N, ...); on the others G's gradients stay None, so
the trainer's AdamW skips G entirely (no weight decay either). The critic, its optimiser state and
the phase counter are the objective's checkpointed state; the teacher is rebuilt from `init` in
`setup`, also on resume.

Batch (arforcing.data.samples.ARWindowSamples): x_cond (B,K,C,H,W), y (B,L,3), rel_t (B,L); the
ground-truth targets are not used (DMD needs no data beyond the conditions).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from arforcing.config import ConfigError, ObjectiveConfig
from arforcing.context import ContextWindow
from arforcing.rollout import renoise_sample_loop
from arforcing.training.objectives.base import (
    ForwardCount, Objective, StepContext, checked_chain, copy_with_weights, loss_terms, refuse_fsdp,
    register_objective,
)
from arforcing.training.objectives.dmd import dmd_gradient, dmd_loss


@dataclass
class SelfForcingConfig(ObjectiveConfig):
    name: str = "self_forcing"
    len_traj_pred: int = 4  # L frames generated per rollout (the window length loaded)
    sampler_chain: str = "trailing4"  # G's few-step list (trailing4 = 999, 749, 499, 249 on 1000 steps)
    score_t_min: int = 20  # DMD and critic timesteps t ~ U{min..max} (Self Forcing: 0.02 T .. 0.98 T)
    score_t_max: int = 980
    generator_every: int = 5  # G updates on every N-th optimizer step, the critic on every one
    critic_lr: float = 4.0e-7
    critic_betas: list[float] = field(default_factory=lambda: [0.0, 0.999])
    critic_weight_decay: float = 0.01
    critic_grad_clip: float = 10.0  # 0 disables clipping
    # the run or model dir whose model weights the teacher and the critic start from ("" = the init
    # weights G starts from); set it when G starts from an ode_regression warm start, as Self Forcing's
    # scores start from the pretrained model while its generator starts from the ODE checkpoint
    teacher_init: str = ""

    def validate(self, cfg) -> None:
        if self.len_traj_pred < 1:
            raise ConfigError(f"objective.len_traj_pred = {self.len_traj_pred}: expected a positive integer")
        if self.generator_every < 1:
            raise ConfigError(f"objective.generator_every = {self.generator_every}: expected a positive integer")
        steps = cfg.diffusion.diffusion_steps
        if not 0 <= self.score_t_min <= self.score_t_max < steps:
            raise ConfigError(
                f"objective.score_t_min/score_t_max = {self.score_t_min}/{self.score_t_max}: expected "
                f"0 <= min <= max < diffusion.diffusion_steps ({steps})")
        if len(self.critic_betas) != 2:
            raise ConfigError(f"objective.critic_betas = {self.critic_betas}: expected two numbers")
        checked_chain(self, "sampler_chain", steps)
        refuse_fsdp(self, cfg, "its teacher and critic are")


@register_objective
class SelfForcingObjective(Objective):
    name = "self_forcing"
    Config = SelfForcingConfig

    def __init__(self, cfg: SelfForcingConfig):
        super().__init__(cfg)
        self.teacher: torch.nn.Module | None = None
        self.critic: torch.nn.Module | None = None
        self.critic_optimizer: torch.optim.Optimizer | None = None
        self.phase = 0  # optimizer steps taken; G updates when phase % generator_every == 0

    # -- self-description ---------------------------------------------------------------------
    @classmethod
    def build_samples(cls, cfg, source, spec, names, common):
        from arforcing.data.samples import ARWindowSamples

        return ARWindowSamples(source, spec, names, len_traj_pred=cfg.objective.len_traj_pred, **common)

    @classmethod
    def horizon(cls, cfg: SelfForcingConfig) -> int:
        return cfg.len_traj_pred

    @classmethod
    def forward_passes(cls, cfg) -> ForwardCount:
        """Expected forwards per micro-batch, averaged over the exit step and the update phase.

        Per frame: G runs s + 1 steps (s uniform over the chain's S steps), one of them with
        gradient on generator steps; the critic's training forward (gradient) every step; the
        teacher's and the critic's scores (no gradient) on generator steps.
        """
        o = cfg.objective
        frames = cfg.train.batch_size * o.len_traj_pred
        generator_forwards = (len(checked_chain(o, "sampler_chain", cfg.diffusion.diffusion_steps)) + 1) / 2
        g = 1.0 / o.generator_every  # fraction of steps that update G
        return ForwardCount(grad=frames * (1.0 + g), no_grad=frames * (generator_forwards - g + 2.0 * g),
                            frames=float(frames))

    # -- networks -----------------------------------------------------------------------------
    def setup(self, model, diffusion, device, config) -> None:
        from arforcing.training.build import load_init_state

        state = load_init_state(config, model)
        if state is None:
            raise ConfigError("objective.name = self_forcing needs pretrained weights for its teacher and critic: "
                              "set init.kind = ours or nwm and init.path (init.kind = scratch gives none)")
        # the teacher and the critic start from the pretrained run's EMA weights (the model it is
        # evaluated with; the reference recipe's teacher is the EMA too): critic == teacher at step 0
        pretrained = state["ema"]
        if self.cfg.teacher_init:
            from arforcing.models.checkpoint import read_weights
            from arforcing.utils.artifacts import resolve

            source = resolve(self.cfg.teacher_init, ("cdit", "checkpoint"))
            pretrained = read_weights(source.weights("ema" if "ema" in source.files else "model"))  # digest verified
        self.teacher = copy_with_weights(model, pretrained, device).eval().requires_grad_(False)
        self.critic = copy_with_weights(model, pretrained, device).train()
        self.critic_optimizer = torch.optim.AdamW(
            self.critic.parameters(), lr=self.cfg.critic_lr, betas=tuple(self.cfg.critic_betas),
            eps=config.optim.eps, weight_decay=self.cfg.critic_weight_decay)
        self.phase = 0

    def generator_step(self) -> bool:
        return self.phase % self.cfg.generator_every == 0

    # -- one micro-batch ----------------------------------------------------------------------
    def step(self, model, diffusion, batch, ctx: StepContext):
        if self.critic is None:
            raise RuntimeError("self_forcing: setup(...) must build the teacher and critic before step")
        x_cond = batch["x_cond"]
        B, L = x_cond.shape[0], self.cfg.len_traj_pred
        if batch["y"].shape[1] < L:
            raise ValueError(f"self_forcing: L = {L} but the batch holds {batch['y'].shape[1]} actions")
        chain = diffusion.respaced(self.cfg.sampler_chain)
        exit_step = int(torch.randint(chain.num_timesteps, (1,), generator=ctx.shared_generator))
        train_g = self.generator_step()
        window = ContextWindow.ground_truth(x_cond)
        sums: dict[str, torch.Tensor] = {}
        for i in range(L):
            # each network conditions on the same frame through its own embedders
            frame = partial(_kwargs, window, batch["y"][:, i], batch["rel_t"][:, i])
            noise = ctx.randn((B, *x_cond.shape[2:]))
            with ctx.micro_step(final=i == L - 1):
                with ctx.autocast(), torch.set_grad_enabled(train_g):
                    x = renoise_sample_loop(chain, model, noise, model_kwargs=frame(model), generator=ctx.generator,
                                            stop=exit_step, grad_at_stop=train_g).float()
                if train_g:
                    loss, summaries = self._dmd(diffusion, x, frame, ctx)
                    ctx.backward(loss / L)
                    _accumulate(sums, summaries)
            if "x_target" in batch:
                ctx.add_visual("target", batch["x_target"][:, i])
            _accumulate(sums, self._critic_backward(diffusion, x.detach(), frame, ctx, L))
            window = window.push(x.detach())  # stop-gradient: the next frame sees a fixed observation
            del x
        metrics = {k: v / L for k, v in sums.items()}
        if ctx.last_micro:
            # the trainer averages every metric over micro-batches: a once-per-step value is
            # reported times the number of micro-batches (1 / loss_scale) so the average equals it
            metrics["critic_grad_norm"] = self._critic_update(model) / ctx.loss_scale
            self.phase += 1
        else:
            metrics["critic_grad_norm"] = torch.tensor(0.0)
        metrics["loss"] = metrics["critic_loss"] + metrics.get("dmd_loss", torch.tensor(0.0))
        metrics.update(generator_step=torch.tensor(float(train_g)), exit_step=torch.tensor(float(exit_step)),
                       frames=torch.tensor(float(B * L)), samples=torch.tensor(float(B)))
        return metrics

    def _dmd(self, diffusion, x, frame, ctx) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(the DMD loss of frame x (B,C,H,W), with its graph into G; detached summaries)."""
        B = x.shape[0]
        t = ctx.randint(self.cfg.score_t_max + 1, B, low=self.cfg.score_t_min)
        with torch.no_grad():  # fp32, outside autocast: at t ~ 980 x̂0 carries ~130x the eps error
            x_t = diffusion.q_sample(x.detach(), t, noise=ctx.randn(x.shape))
            real = diffusion.p_mean_variance(self.teacher, x_t, t, model_kwargs=frame(self.teacher))["pred_xstart"]
            fake = diffusion.p_mean_variance(self.critic, x_t, t, model_kwargs=frame(self.critic))["pred_xstart"]
            real, fake = real.float(), fake.float()
            grad, normaliser = dmd_gradient(x, real, fake)
        loss = dmd_loss(x, grad)
        xd = x.detach()
        ctx.add_visual("generator frame", xd)
        ctx.add_visual("teacher x0 (real score)", real)
        ctx.add_visual("critic x0 (fake score)", fake)
        return loss, {
            "dmd_loss": loss.detach().float(),
            "dmd_normaliser": normaliser.mean(),  # mean|x - real|: the teacher's distance to G's frame
            "dmd_grad_abs": grad.abs().mean(),
            "dmd_t": t.float().mean(),
            # G's, the teacher's and the critic's x̂0 side by side: spread, saturation, agreement
            "x0_gen_std": xd.std(), "x0_real_std": real.std(), "x0_fake_std": fake.std(),
            "x0_gen_absmax": xd.abs().amax(), "x0_real_absmax": real.abs().amax(),
            "x0_fake_absmax": fake.abs().amax(),
            "x0_fake_vs_gen": (fake - xd).abs().mean(), "x0_fake_vs_real": (fake - real).abs().mean(),
        }

    def _critic_backward(self, diffusion, x, frame, ctx, L) -> dict[str, torch.Tensor]:
        """The critic's diffusion loss on the detached frame x, backpropagated into F (1/L of the mean)."""
        B = x.shape[0]
        t = ctx.randint(self.cfg.score_t_max + 1, B, low=self.cfg.score_t_min)
        noise = ctx.randn(x.shape)
        with ctx.autocast():
            out = diffusion.training_losses(self.critic, x, t, model_kwargs=frame(self.critic), noise=noise)
            terms = loss_terms(out)
        ctx.backward(terms["loss"] / L)
        return {f"critic_{k}": v.detach().float() for k, v in terms.items()}

    def _critic_update(self, model) -> torch.Tensor:
        """All-reduce (DDP), clip and apply the critic's gradients; returns the pre-clip norm."""
        params = [p for p in self.critic.parameters() if p.grad is not None]
        if isinstance(model, DistributedDataParallel):
            world = dist.get_world_size()
            for p in params:
                dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
                p.grad.div_(world)
        clip = self.cfg.critic_grad_clip if self.cfg.critic_grad_clip > 0 else float("inf")
        norm = torch.nn.utils.clip_grad_norm_(params, clip)
        if not torch.isfinite(norm):
            raise FloatingPointError(f"self_forcing: non-finite critic gradient norm ({float(norm)}) at phase "
                                     f"{self.phase}; the critic was not updated")
        self.critic_optimizer.step()
        self.critic_optimizer.zero_grad(set_to_none=True)
        return norm.detach().float().cpu()

    # -- checkpointed state -------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Flat tensors (the checkpoint stores them with safetensors): critic/<param>,
        critic_optimizer/<index>/<name>, phase. The optimiser's hyperparameters come from the config."""
        out = {f"critic/{k}": v for k, v in self.critic.state_dict().items()}
        for index, entries in self.critic_optimizer.state_dict()["state"].items():
            for key, value in entries.items():
                if not isinstance(value, torch.Tensor):
                    raise TypeError(f"self_forcing: critic optimiser state {index}/{key} is not a tensor")
                out[f"critic_optimizer/{index}/{key}"] = value
        out["phase"] = torch.tensor(self.phase, dtype=torch.int64)
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if "phase" not in state:
            raise ValueError(f"self_forcing: the checkpoint's objective state has no 'phase' (keys: "
                             f"{sorted(state)[:5]}...); was it written by another schedule?")
        critic = {k.split("/", 1)[1]: v for k, v in state.items() if k.startswith("critic/")}
        self.critic.load_state_dict(critic)
        entries: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in state.items():
            if key.startswith("critic_optimizer/"):
                _, index, name = key.split("/")
                entries.setdefault(int(index), {})[name] = value
        groups = self.critic_optimizer.state_dict()["param_groups"]
        self.critic_optimizer.load_state_dict({"state": entries, "param_groups": groups})
        self.phase = int(state["phase"])


def _kwargs(window: ContextWindow, y: torch.Tensor, rel_t: torch.Tensor, net) -> dict:
    """The diffusion's model_kwargs for `net` predicting the frame after `window` under action y."""
    return {"cond": window.condition(net, y, rel_t)}


def _accumulate(sums: dict[str, torch.Tensor], terms: dict[str, torch.Tensor]) -> None:
    for key, value in terms.items():
        sums[key] = sums.get(key, 0.0) + value.detach().float().cpu()
