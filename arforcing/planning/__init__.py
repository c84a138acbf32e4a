"""Planning with the world model in the loop (paper: Closed-Loop Planning, Trajectory Planning).

- `planner`: the interface every planner offers (`Planner`: `plan(PlanningInput) -> [Plan]`, with
  `Observation`s of true frames and goal frames in, poses of the next steps out) and the world
  model as planners see it (`PlanningModel`);
- `cem`: the CEM planner (`CEMPlanner`; `cem_plan`, `CEMConfig`), candidate scoring as one rollout
  batch (`score_candidates`), chained open-loop decisions (`plan_open_loop`) and
  `rollout_predictor` (the rollout engine as a `Predictor`);
- `proposals`: `RankedProposals` (a proposer's candidates ranked by a world model) and
  `FileProposals` (candidates read from a file);
- `costs`: terminal costs `LPIPSCost` (the paper's) and `LatentMSECost` (weight-free), `build_cost`;
- `parameterization`: NWM's 3-D straight-line plan and free per-step actions, per-dataset priors,
  SE(2) pose helpers, external proposals (`load_proposals`, `proposal_actions`).

The third planner, a navigation policy alone, is `arforcing.evaluation.policy_planning.PolicyPlanner`.
The evaluations that take any planner are `arforcing.evaluation.planning` (open loop, `eval plan`)
and `arforcing.evaluation.closed_loop` (the embedded world, `eval closed-loop`); see docs/planning.md.
"""

from arforcing.planning.cem import (
    CEMConfig,
    CEMPlanner,
    PlanResult,
    Predictor,
    cem_plan,
    plan_open_loop,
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
from arforcing.planning.planner import Candidates, Observation, Plan, Planner, PlanningInput, PlanningModel, Proposer
from arforcing.planning.proposals import FileProposals, RankedProposals

__all__ = [
    "CEMConfig", "CEMPlanner", "PlanResult", "Predictor", "cem_plan", "plan_open_loop", "rollout_predictor",
    "score_candidates", "CostUnavailableError", "LatentMSECost", "LPIPSCost", "PlanningCost", "build_cost",
    "NWMParameterization", "Parameterization", "PerStepParameterization", "PlanPrior", "get_parameterization",
    "load_proposals", "plan_prior", "proposal_actions", "Candidates", "Observation", "Plan", "Planner",
    "PlanningInput", "PlanningModel", "Proposer", "FileProposals", "RankedProposals",
]
