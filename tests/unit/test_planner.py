"""The planner contract on tiny inputs: CEMPlanner, PolicyPlanner, RankedProposals, FileProposals, Observation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arforcing.data.registry import DatasetSpec
from arforcing.planning.cem import CEMConfig, CEMPlanner
from arforcing.planning.costs import LatentMSECost
from arforcing.planning.parameterization import PlanPrior, Proposals, get_parameterization, proposal_actions
from arforcing.planning.planner import Observation, PlanningInput, PlanningModel
from arforcing.planning.proposals import FileProposals, RankedProposals

SPEC = DatasetSpec("toy", 0.25)


class _ZeroTokenizer:
    """Every frame encodes to zeros, so the latent cost of a prediction is its squared size."""

    def latent_shape(self, image_size):
        return (1, 2, 2)

    def encode(self, images, generator=None):
        return torch.zeros(images.shape[0], 1, 2, 2)


def forward_model() -> PlanningModel:
    """A world model whose final frame is 1 + the sum of the normalised forward actions: the cost to a
    zero goal is lowest for the candidate whose forward actions sum closest to -1."""

    def predict(x_cond, actions, generator):
        out = torch.zeros(actions.shape[0], actions.shape[1], 1, 2, 2)
        out[:, -1] = 1 + actions[..., 0].sum(dim=1)[:, None, None, None]
        return out

    return PlanningModel(predict, _ZeroTokenizer(), 8, 4, (1, 2, 2), torch.device("cpu"), {"name": "forward"})


def observations(n: int, goals: int = 1) -> list[Observation]:
    frame = np.zeros((8, 8, 3), np.uint8)
    return [Observation([frame] * 4, [frame] * goals, key=i) for i in range(n)]


def test_observation_repeats_the_oldest_frame_where_fewer_were_seen():
    frames = [np.full((2, 2, 3), i, np.uint8) for i in range(3)]
    obs = Observation(frames, [frames[0]])
    assert [int(f[0, 0, 0]) for f in obs.frames(5)] == [0, 0, 0, 1, 2]
    assert [int(f[0, 0, 0]) for f in obs.frames(2)] == [1, 2]
    assert obs.images(2, 4, "cpu").shape == (2, 3, 4, 4)


def cem(prior_std=(0.04, 0.1, 0.1)):
    prior = PlanPrior((-0.0667, 0.0, 0.0), prior_std)
    return CEMPlanner(forward_model(), LatentMSECost(), CEMConfig(8, 2, 1, 1), get_parameterization("nwm", 8, SPEC),
                      prior)


def test_cem_planner_plans_each_observation_and_chains_decisions():
    planner = cem()
    plans = planner.plan(PlanningInput(observations(2, goals=2), 16, torch.Generator().manual_seed(0)))
    assert len(plans) == 2
    for p in plans:
        assert p.positions.shape == (16, 2) and p.yaw.shape == (16,) and p.positions.dtype == np.float64
        assert len(p.extras["decision_cost"]) == len(p.extras["final_cost"]) == 2  # one per 8-step decision
    again = planner.plan(PlanningInput(observations(2, goals=2), 16, torch.Generator().manual_seed(0)))
    np.testing.assert_array_equal(plans[0].positions, again[0].positions)
    (single,) = planner.plan(PlanningInput(observations(1), 8, torch.Generator().manual_seed(0), extras=False))
    assert single.extras == {} and single.positions.shape == (8, 2)
    with pytest.raises(ValueError, match="decisions of 8 steps"):
        planner.plan(PlanningInput(observations(1), 5, torch.Generator()))
    assert planner.settings()["param"] == "nwm" and planner.settings()["cem"]["candidates"] == 8


class _Fixed:
    """A proposer of fixed candidates: k straight lines of 1..k spacing units per step."""

    identity = {"name": "fixed"}

    def propose(self, inp, n):
        steps = np.arange(1, n + 1, dtype=np.float64)[:, None, None] * np.array([1.0, 0.0])
        pos = np.cumsum(np.broadcast_to(steps, (n, inp.horizon, 2)), axis=1)
        return [(pos, np.zeros((n, inp.horizon)))] * len(inp.observations)


def test_ranked_proposals_picks_the_lowest_world_model_cost():
    ranker = RankedProposals(_Fixed(), forward_model(), LatentMSECost(), 4, repeats=2, spec=SPEC)
    plans = ranker.plan(PlanningInput(observations(2), 8, torch.Generator().manual_seed(0)))
    for p in plans:
        c = p.candidates
        assert c.positions.shape == (4, 8, 2) and c.cost.shape == (4,)
        actions = proposal_actions(c.positions, c.yaw, SPEC)
        np.testing.assert_allclose(c.cost, (1 + actions[..., 0].sum(axis=1)) ** 2, rtol=1e-5)
        assert c.ranking[0] == int(np.argmin(c.cost))
        np.testing.assert_array_equal(p.positions, c.positions[c.ranking[0]])


def test_file_proposals_read_the_row_of_each_observation():
    pos = np.arange(2 * 3 * 4 * 2, dtype=np.float64).reshape(2, 3, 4, 2)
    props = FileProposals(Proposals(["a", "b"], [3, 5], pos, np.zeros((2, 3, 4)), False), "props.json")
    obs = observations(2)[::-1]  # keys 1, 0
    (p1, _), (p0, _) = props.propose(PlanningInput(obs, 4, torch.Generator()), 2)
    np.testing.assert_array_equal(p1, pos[1, :2])
    np.testing.assert_array_equal(p0, pos[0, :2])
    with pytest.raises(ValueError, match="row as key"):
        props.propose(PlanningInput([Observation([], [])], 4, torch.Generator()), 2)


def test_policy_planner_plans_alone_and_proposes(policies):
    from arforcing.evaluation.policy_planning import PolicyPlanner

    gnm, nomad = PolicyPlanner(policies["gnm"]), PolicyPlanner(policies["nomad"])
    inp = PlanningInput(observations(2), 8, torch.Generator().manual_seed(0))
    for planner in (gnm, nomad):
        plans = planner.plan(inp)
        assert len(plans) == 2 and all(p.positions.shape == (8, 2) and p.yaw.shape == (8,) for p in plans)
    proposed = nomad.propose(PlanningInput(observations(2), 8, torch.Generator().manual_seed(0)), 3)
    assert [p.shape for p, _ in proposed] == [(3, 8, 2)] * 2
    with pytest.raises(ValueError, match="deterministic"):
        gnm.propose(inp, 3)
    assert gnm.cost is None and gnm.mode == "policy"
