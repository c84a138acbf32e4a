"""A proposer's candidate paths ranked by a world model (the paper's "NWM + NoMaD xN").

`RankedProposals(proposer, world_model, cost, n)` is a `Planner`: per observation the proposer
(`planner.Proposer`: a NoMaD policy's samples, or `FileProposals` read from a file) gives n
candidate paths; each becomes per-step actions in the training convention
(`parameterization.proposal_actions`), the world model rolls it out `repeats` times from the
observation's context, and the candidate whose final frames are closest to the final goal under
`cost` (mean over the repeats) is the plan. All S x repeats x n rollouts are one batch (or chunks
of `max_batch` rows, `cem.score_candidates`). The proposer draws from the input's generator
first, then the rollouts.
"""

from __future__ import annotations

import numpy as np
import torch

from arforcing.data.registry import DatasetSpec
from arforcing.planning.cem import score_candidates
from arforcing.planning.costs import PlanningCost
from arforcing.planning.parameterization import Proposals, proposal_actions
from arforcing.planning.planner import (
    Candidates,
    Plan,
    PlanningInput,
    PlanningModel,
    Proposer,
    check_model_frames,
    check_model_latents,
    goal_representation,
)


class RankedProposals:
    """`n` candidates of `proposer` per observation, the lowest world-model cost wins (module doc)."""

    mode = "proposals"

    def __init__(self, proposer: Proposer, world_model: PlanningModel, cost: PlanningCost, n: int, *,
                 repeats: int = 3, max_batch: int | None = None, spec: DatasetSpec):
        if n < 1 or repeats < 1:
            raise ValueError(f"RankedProposals needs n >= 1 candidates and repeats >= 1, got {n} and {repeats}")
        check_model_latents(world_model)
        self.proposer, self.world_model, self.cost, self.n = proposer, world_model, cost, n
        self.repeats, self.max_batch, self.spec = repeats, max_batch, spec
        self.identity, self.device = world_model.identity, world_model.device
        self.context_size = world_model.context_size

    def settings(self) -> dict:
        return {"cost": self.cost.name, "proposals": self.n, "repeats": self.repeats, "max_batch": self.max_batch,
                "proposer": self.proposer.identity}

    def check_frames(self, width: int, height: int, source: str) -> None:
        check_model_frames(self.world_model, width, height, source)

    @torch.no_grad()
    def plan(self, inp: PlanningInput) -> list[Plan]:
        wm, obs = self.world_model, inp.observations
        proposed = self.proposer.propose(inp, self.n)
        pos = np.stack([p for p, _ in proposed])[:, :, :inp.horizon]
        yaw = np.stack([y for _, y in proposed])[:, :, :inp.horizon]
        actions = torch.as_tensor(proposal_actions(pos, yaw, self.spec), dtype=torch.float32, device=wm.device)
        x_cond = torch.stack([o.latents(wm.tokenizer, wm.image_size, self.context_size, wm.device) for o in obs])
        goal = torch.cat([goal_representation(self.cost, wm, o, 1) for o in obs])
        cost = score_candidates(wm.predict, self.cost, x_cond, goal, actions, self.repeats, inp.generator,
                                self.max_batch).cpu().numpy()
        plans = []
        for i in range(len(obs)):
            chosen = int(np.argmin(cost[i]))
            plans.append(Plan(pos[i, chosen], yaw[i, chosen], Candidates(pos[i], yaw[i], cost[i])))
        return plans


class FileProposals:
    """A `Proposer` reading `parameterization.Proposals` (a proposals file): an observation's key is
    its row; the first n candidates of the row."""

    def __init__(self, proposals: Proposals, source: str):
        self.proposals = proposals
        self.identity = {"name": "proposals file", "source": source}

    def propose(self, inp: PlanningInput, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
        rows = [o.key for o in inp.observations]
        if any(r is None for r in rows):
            raise ValueError("proposals from a file are made for given samples: each observation needs its row as key")
        return [(self.proposals.positions[r, :n], self.proposals.yaw[r, :n]) for r in rows]
