"""Planning with the world model in the loop (paper: Closed-Loop Planning, Trajectory Planning).

- `cem`: the CEM planner (`cem_plan`, `CEMConfig`), candidate scoring as one rollout batch
  (`score_candidates`), chained open-loop decisions (`plan_open_loop`), ranking of given action
  sequences (`rank_proposals`), and `rollout_predictor` (the rollout engine as a `Predictor`);
- `costs`: terminal costs `LPIPSCost` (the paper's) and `LatentMSECost` (weight-free), `build_cost`;
- `parameterization`: NWM's 3-D straight-line plan and free per-step actions, per-dataset priors,
  SE(2) pose helpers, external proposals (`load_proposals`, `proposal_actions`).

The evaluations that use them are `arforcing.evaluation.planning` (open loop, `eval plan`) and
`arforcing.evaluation.closed_loop` (the embedded world, `eval closed-loop`); see docs/planning.md.
"""

from arforcing.planning.cem import (
    CEMConfig,
    PlanResult,
    Predictor,
    cem_plan,
    plan_open_loop,
    rank_proposals,
    rollout_predictor,
    score_candidates,
)
from arforcing.planning.costs import CostUnavailableError, LatentMSECost, LPIPSCost, PlanningCost, build_cost
from arforcing.planning.parameterization import (
    NWMParameterization,
    Parameterization,
    PerStepParameterization,
    PlanPrior,
    get_parameterization,
    load_proposals,
    plan_prior,
    proposal_actions,
)

__all__ = [
    "CEMConfig", "PlanResult", "Predictor", "cem_plan", "plan_open_loop", "rank_proposals", "rollout_predictor",
    "score_candidates", "CostUnavailableError", "LatentMSECost", "LPIPSCost", "PlanningCost", "build_cost",
    "NWMParameterization", "Parameterization", "PerStepParameterization", "PlanPrior", "get_parameterization",
    "load_proposals", "plan_prior", "proposal_actions",
]
