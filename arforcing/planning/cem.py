"""Cross-entropy-method planning with the world model in the loop (paper: Trajectory Planning).

Per CEM iteration, for each of S planning samples: draw M candidate decision vectors from a
diagonal Gaussian, turn them into per-step actions (a `Parameterization`), roll each candidate out
R times with the world model (different diffusion noise), average the terminal cost of the R final
frames, keep the E lowest-cost candidates and refit the Gaussian to them (mean, unbiased std as
NWM). The plan is the final mean. All S x R x M rollouts of an iteration go through the rollout
engine as one batch (optionally split into chunks of `max_batch` to bound memory).

Paper / NWM defaults: M = 120 candidates, E = 5 elites, R = 3 repeats, horizon 8, 1 iteration.

`plan_open_loop` chains several decisions in imagination (each starts from the world model's
rollout of the previous decision's chosen actions); `CEMPlanner` offers both as a `Planner`
(`arforcing.planning.planner`).
Randomness: one explicit torch.Generator drives the candidate draws and the rollouts, so a plan
is a function of (inputs, config, generator state).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import torch

from arforcing.planning.costs import PlanningCost
from arforcing.planning.parameterization import Parameterization, PlanPrior, compose_poses
from arforcing.planning.planner import (
    Plan,
    PlanningInput,
    PlanningModel,
    check_model_frames,
    check_model_latents,
    goal_representation,
    rounded,
)

# predict(x_cond (B, K, C, h, w), actions (B, N, 3), generator) -> latents (B, N, C, h, w)
Predictor = Callable[[torch.Tensor, torch.Tensor, torch.Generator], torch.Tensor]


def rollout_predictor(
    model: Callable,
    diffusion,
    *,
    sampler: str = "ddim",
    steps: int | str | None = 10,
    eta: float = 0.0,
    rel_t: float = 1.0 / 128.0,
    update=None,
    tokenizer=None,
    clip_denoised: bool = False,
    bf16: bool = False,
) -> Predictor:
    """A `Predictor` backed by `arforcing.rollout.rollout` (one step = one frame: rel_t = 1/128).

    clip_denoised: clip x̂0 to [-1, 1] in every denoising step (off = NWM's behaviour).
    update: an `arforcing.context.ContextUpdate` (default: frames enter the context as sampled).
    bf16: run the model under CUDA bf16 autocast (as NWM's planner does); returns float32 latents.
    CUDA only; whether it pays is measured by benchmarks/levers.py on a GPU."""
    from arforcing.context import ContextUpdate
    from arforcing.rollout import rollout

    update = update or ContextUpdate()

    def predict(x_cond: torch.Tensor, actions: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        if bf16 and x_cond.device.type != "cuda":
            raise ValueError(f"bf16 inference is a CUDA option; the planner runs on {x_cond.device}")
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            out = rollout(model, diffusion, x_cond, actions, rel_t, sampler=sampler, steps=steps, eta=eta,
                          generator=generator, update=update, tokenizer=tokenizer,
                          clip_denoised=clip_denoised)
        return out.float()

    return predict


@dataclass(frozen=True)
class CEMConfig:
    candidates: int = 120
    elites: int = 5
    repeats: int = 3
    iters: int = 1
    max_batch: int | None = None  # rollout chunk size (rows of the S*R*M batch); None = one batch

    def __post_init__(self) -> None:
        for field in ("candidates", "elites", "repeats", "iters"):
            if getattr(self, field) < 1:
                raise ValueError(f"CEM {field} must be >= 1, got {getattr(self, field)}")
        if self.elites > self.candidates:
            raise ValueError(f"CEM elites ({self.elites}) cannot exceed candidates ({self.candidates})")
        if self.elites < 2 and self.iters > 1:
            raise ValueError("CEM needs >= 2 elites to refit a std over several iterations")
        if self.max_batch is not None and self.max_batch < 1:
            raise ValueError(f"CEM max_batch must be >= 1, got {self.max_batch}")


@dataclass
class PlanResult:
    """Outcome of `cem_plan` for S samples (all tensors on the planning device).

    z (S, D) final decision; actions (S, N, 3); positions (S, N, 2) spacing units and yaw (S, N),
    start frame; mean / std (S, D) final distribution; best_cost / elite_cost (iters, S): lowest
    and mean elite cost per iteration; rollout_frames: predicted frames spent (throughput).
    """

    z: torch.Tensor
    actions: torch.Tensor
    positions: torch.Tensor
    yaw: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    best_cost: torch.Tensor
    elite_cost: torch.Tensor
    rollout_frames: int


def _expand(x: torch.Tensor, repeats: int, m: int) -> torch.Tensor:
    """(S, ...) -> (S*repeats*m, ...) in (s, r, m) order."""
    s = x.shape[0]
    return x[:, None, None].expand(s, repeats, m, *x.shape[1:]).reshape(s * repeats * m, *x.shape[1:])


def score_candidates(
    predict: Predictor,
    cost: PlanningCost,
    x_cond: torch.Tensor,
    goal: torch.Tensor,
    actions: torch.Tensor,
    repeats: int,
    generator: torch.Generator,
    max_batch: int | None = None,
) -> torch.Tensor:
    """Mean terminal cost of candidate action sequences over `repeats` stochastic rollouts.

    x_cond (S, K, C, h, w) context latents; goal (S, ...) prepared by the cost; actions (S, M, N, 3)
    -> cost (S, M). The S*R*M rollouts form one batch (or chunks of `max_batch` rows).
    """
    s, m = actions.shape[:2]
    if x_cond.shape[0] != s or goal.shape[0] != s:
        raise ValueError(f"score_candidates: {s} samples of actions but x_cond {x_cond.shape[0]}, goal {goal.shape[0]}")
    flat_actions = actions[:, None].expand(s, repeats, *actions.shape[1:]).reshape(-1, *actions.shape[2:])
    flat_cond = _expand(x_cond, repeats, m)
    flat_goal = _expand(goal, repeats, m)
    step = max_batch or flat_actions.shape[0]
    costs = []
    for i in range(0, flat_actions.shape[0], step):
        pred = predict(flat_cond[i : i + step], flat_actions[i : i + step], generator)
        costs.append(cost(pred[:, -1], flat_goal[i : i + step]))
    return torch.cat(costs).reshape(s, repeats, m).mean(dim=1)


def cem_plan(
    predict: Predictor,
    cost: PlanningCost,
    param: Parameterization,
    x_cond: torch.Tensor,
    goal: torch.Tensor,
    config: CEMConfig,
    generator: torch.Generator,
    prior: PlanPrior | None = None,
    mean: torch.Tensor | None = None,
    std: torch.Tensor | None = None,
) -> PlanResult:
    """Plan `param.horizon` steps from context x_cond (S, K, C, h, w) towards `goal` (S, ...).

    The initial distribution is `mean`/`std` ((D,) or (S, D)) if given, else `param.initial(prior)`.
    `goal` must already be prepared with `cost.goal_from_latent` / `goal_from_image`.
    """
    s, device = x_cond.shape[0], x_cond.device
    if mean is None or std is None:
        if prior is None:
            raise ValueError("cem_plan needs a prior or an explicit mean and std")
        mean, std = param.initial(prior)
    mu = mean.to(device, torch.float32).expand(s, param.dim).clone()
    sigma = std.to(device, torch.float32).expand(s, param.dim).clone()
    best, elite_mean = [], []
    m, e = config.candidates, config.elites
    for _ in range(config.iters):
        eps = torch.randn((s, m, param.dim), generator=generator, device=generator.device).to(device)
        z = mu[:, None] + sigma[:, None] * eps  # (S, M, D)
        actions = param.actions(z.reshape(s * m, -1)).reshape(s, m, param.horizon, 3)
        c = score_candidates(predict, cost, x_cond, goal, actions, config.repeats, generator, config.max_batch)
        order = torch.argsort(c, dim=1, stable=True)[:, :e]
        elites = torch.gather(z, 1, order[..., None].expand(-1, -1, param.dim))
        mu = elites.mean(dim=1)
        sigma = elites.std(dim=1) if e > 1 else sigma
        elite_cost = torch.gather(c, 1, order)
        best.append(elite_cost[:, 0])
        elite_mean.append(elite_cost.mean(dim=1))
    positions, yaw = param.poses(mu)
    return PlanResult(
        z=mu,
        actions=param.actions(mu),
        positions=positions,
        yaw=yaw,
        mean=mu,
        std=sigma,
        best_cost=torch.stack(best),
        elite_cost=torch.stack(elite_mean),
        rollout_frames=config.iters * s * config.repeats * m * param.horizon,
    )


@dataclass
class OpenLoopPlan:
    """A chained open-loop plan for S samples: positions (S, H, 2), yaw (S, H) in the start frame
    (spacing units, radians); actions (S, H, 3) the conditioning fed per step; decision_cost
    (S, m): best elite cost of each decision; final_cost (S, m): cost of one rollout of each chosen
    decision against its goal; rollout_frames: predicted frames spent."""

    positions: torch.Tensor
    yaw: torch.Tensor
    actions: torch.Tensor
    decision_cost: torch.Tensor
    final_cost: torch.Tensor
    rollout_frames: int


def plan_open_loop(
    predict: Predictor,
    cost: PlanningCost,
    param: Parameterization,
    cem: CEMConfig,
    x_cond: torch.Tensor,
    goals: torch.Tensor,
    prior: PlanPrior,
    generator: torch.Generator,
) -> OpenLoopPlan:
    """Chain m = goals.shape[1] decisions of `param.horizon` steps each (see module doc).

    x_cond (S, K, C, h, w) real context latents; goals (S, m, ...) prepared by `cost`, goal j is
    the target of decision j.
    """
    s, k = x_cond.shape[:2]
    ctx = x_cond
    base_pos = x_cond.new_zeros((s, 2))
    base_yaw = x_cond.new_zeros((s,))
    positions, yaws, actions, dec_cost, fin_cost = [], [], [], [], []
    frames = 0
    for j in range(goals.shape[1]):
        res = cem_plan(predict, cost, param, ctx, goals[:, j], cem, generator, prior)
        pos, yaw = compose_poses(base_pos, base_yaw, res.positions, res.yaw)
        positions.append(pos)
        yaws.append(yaw)
        actions.append(res.actions)
        dec_cost.append(res.best_cost[-1])
        base_pos, base_yaw = pos[:, -1], yaw[:, -1]
        # Imagine the chosen actions once: the next decision's context, and the chosen plan's cost.
        pred = predict(ctx, res.actions, generator)
        fin_cost.append(cost(pred[:, -1], goals[:, j]))
        ctx = torch.cat((ctx, pred), dim=1)[:, -k:]
        frames += res.rollout_frames + s * param.horizon
    return OpenLoopPlan(
        positions=torch.cat(positions, 1),
        yaw=torch.cat(yaws, 1),
        actions=torch.cat(actions, 1),
        decision_cost=torch.stack(dec_cost, 1),
        final_cost=torch.stack(fin_cost, 1),
        rollout_frames=frames,
    )


class CEMPlanner:
    """CEM with `world_model` in the loop under `cost` (a `Planner`): decisions of `param.horizon`
    steps; a horizon of m decisions chains them in imagination (`plan_open_loop`) towards the m
    goals of each observation. Records per sample `decision_cost` and `final_cost` (the cost of one
    rollout of each chosen decision); without extras a single decision skips that rollout."""

    mode = "cem"

    def __init__(self, world_model: PlanningModel, cost: PlanningCost, cem: CEMConfig, param: Parameterization,
                 prior: PlanPrior):
        check_model_latents(world_model)
        self.world_model, self.cost, self.cem, self.param, self.prior = world_model, cost, cem, param, prior
        self.identity, self.device = world_model.identity, world_model.device
        self.context_size = world_model.context_size

    def settings(self) -> dict:
        return {"param": self.param.name, "cost": self.cost.name, "cem": asdict(self.cem), "prior": asdict(self.prior)}

    def check_frames(self, width: int, height: int, source: str) -> None:
        check_model_frames(self.world_model, width, height, source)

    @torch.no_grad()
    def plan(self, inp: PlanningInput) -> list[Plan]:
        n = self.param.horizon
        if inp.horizon % n:
            raise ValueError(f"CEM plans decisions of {n} steps; a horizon of {inp.horizon} is not a whole number")
        m, wm = inp.horizon // n, self.world_model
        # goals before the context: the closed loop seeds its encodings in the order they are asked for
        goals = torch.stack([goal_representation(self.cost, wm, o, m) for o in inp.observations])
        x_cond = torch.stack([o.latents(wm.tokenizer, wm.image_size, self.context_size, wm.device)
                              for o in inp.observations])
        if m == 1 and not inp.extras:
            res = cem_plan(wm.predict, self.cost, self.param, x_cond, goals[:, 0], self.cem, inp.generator, self.prior)
            return [Plan(res.positions[i].double().cpu().numpy(), res.yaw[i].double().cpu().numpy())
                    for i in range(len(inp.observations))]
        chained = plan_open_loop(wm.predict, self.cost, self.param, self.cem, x_cond, goals, self.prior, inp.generator)
        return [Plan(chained.positions[i].double().cpu().numpy(), chained.yaw[i].double().cpu().numpy(),
                     extras={"decision_cost": rounded(chained.decision_cost[i].cpu()),
                             "final_cost": rounded(chained.final_cost[i].cpu())})
                for i in range(len(inp.observations))]
