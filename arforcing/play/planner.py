"""Plan to a goal image in a play session: one CEM decision with the world model in the loop.

A decision is what the closed-loop evaluation (`evaluation.closed_loop.run_episode`) makes at every
re-plan: from the last K true frames, `cem_plan` searches `DECISION_STEPS` (8) steps of the
"nwm" parameterisation under the dataset's prior (`plan_prior`) for the plan whose predicted final
frame is closest to the goal image under the planning cost (LPIPS or the latent distance). Far goals
are reached the same way as there: drive the plan, then plan again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from arforcing.evaluation.closed_loop import DECISION_STEPS
from arforcing.planning.planner import PlanningModel
from arforcing.planning.cem import CEMConfig, cem_plan
from arforcing.planning.costs import PlanningCost
from arforcing.planning.parameterization import get_parameterization, plan_prior


@dataclass
class PlannedPath:
    """One decision: normalised model actions (N, 3), poses in the start frame (positions (N, 2) in
    spacing units, yaw (N,)), the imagined frames of one rollout of the chosen actions (N, 3, S, S)
    and the best elite cost."""

    actions: np.ndarray
    positions: np.ndarray
    yaw: np.ndarray
    frames: torch.Tensor
    cost: float


class GoalPlanner:
    """CEM towards a goal image with `model` (a `PlanningModel`) and `cost` (see module docstring)."""

    def __init__(self, model: PlanningModel, cost: PlanningCost, cem: CEMConfig, dataset: str, spec,
                 param: str = "nwm"):
        self.model, self.cost, self.cem = model, cost, cem
        self.param = get_parameterization(param, DECISION_STEPS, spec)
        self.prior = plan_prior(dataset, spec)

    def describe(self) -> dict:
        return {"cost": self.cost.name, "candidates": self.cem.candidates, "elites": self.cem.elites,
                "repeats": self.cem.repeats, "iters": self.cem.iters, "steps": DECISION_STEPS,
                "parameterization": self.param.name, "prior": self.prior.source}

    def _encode(self, images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        return self.model.tokenizer.encode(images.to(self.model.device), generator=generator)

    @torch.no_grad()
    def plan(self, context: torch.Tensor, goal: torch.Tensor, generator: torch.Generator) -> PlannedPath:
        """context (K, 3, S, S) true frames, oldest first; goal (3, S, S) -> the chosen decision."""
        x_cond = self._encode(context, generator)[None]
        if self.cost.uses_images:
            goal_repr = self.cost.goal_from_image(goal[None].to(self.model.device))
        else:
            goal_repr = self.cost.goal_from_latent(self._encode(goal[None], generator))
        res = cem_plan(self.model.predict, self.cost, self.param, x_cond, goal_repr, self.cem, generator, self.prior)
        latents = self.model.predict(x_cond, res.actions, generator)[0]
        frames = self.model.tokenizer.decode(latents, size=self.model.image_size).clamp(-1, 1).float().cpu()
        return PlannedPath(actions=res.actions[0].double().cpu().numpy(),
                           positions=res.positions[0].double().cpu().numpy(), yaw=res.yaw[0].double().cpu().numpy(),
                           frames=frames, cost=float(res.best_cost[-1, 0]))
