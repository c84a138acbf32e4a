"""Planning with policies: the policy alone, NoMaD proposals ranked by a world model, closed loop."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from arforcing.data.registry import get_dataset
from arforcing.demo.policies import evaluate_world_policies, policy_alone, policy_proposals
from arforcing.evaluation import policy_planning as pp
from arforcing.planning.costs import LatentMSECost
from arforcing.planning.parameterization import proposal_actions
from arforcing.planning.planner import PlanningModel
from arforcing.policies import build_policy, get_policy_config
from arforcing.policies.checkpoint import save_policy

DATASET = "world_office"



class _ZeroTokenizer:
    """Every frame encodes to zeros: the goal latent is 0 and the latent cost is |prediction|^2."""

    def latent_shape(self, image_size):
        return (1, 2, 2)

    def encode(self, images, generator=None):
        return torch.zeros(images.shape[0], 1, 2, 2)

    def decode(self, latents, size=None):
        raise AssertionError("the latent cost never decodes")


def _forward_sum_model():
    """A stand-in world model whose final frame is the sum of the normalised forward actions."""

    def predict(x_cond, actions, generator):
        final = actions[..., 0].sum(dim=1)  # (B,)
        out = torch.zeros(actions.shape[0], actions.shape[1], 1, 2, 2)
        out[:, -1] = final[:, None, None, None]
        return out

    return PlanningModel(predict, _ZeroTokenizer(), 8, 4, (1, 2, 2), torch.device("cpu"), {"name": "forward-sum"})


def test_ranking_picks_the_lowest_cost_proposal(smoke_world, policies, tmp_path):
    planner = pp.PolicyPlanner(policies["nomad"])
    results = policy_proposals(planner, _forward_sum_model(), LatentMSECost(), (3, 6), smoke_world, DATASET, tmp_path,
                               repeats=1, limit=3, progress=False)
    assert set(results) == {f"plan_{DATASET}_x3.json", f"plan_{DATASET}_x6.json"}
    spec = get_dataset(DATASET, root=smoke_world)
    for n in (3, 6):
        doc = json.loads((tmp_path / f"plan_{DATASET}_x{n}.json").read_text())
        assert doc["mode"] == "policy_proposals" and doc["n_proposals"] == n and doc["horizons"]["2"]["n"] == 3
        for rec in doc["samples"]:
            pos = np.asarray(rec["proposals"]["positions"])
            yaw = np.asarray(rec["proposals"]["yaw"])
            assert pos.shape == (n, 8, 2)
            cost = proposal_actions(pos, yaw, spec)[..., 0].sum(axis=1) ** 2  # recomputed independently
            np.testing.assert_allclose(rec["cost"], cost, rtol=1e-4, atol=1e-5)
            assert rec["chosen"] == int(np.argmin(cost))
            gt = np.asarray(rec["gt"]["positions"])
            chosen_ate = np.sqrt(np.mean(np.sum((pos[rec["chosen"]] - gt) ** 2, axis=-1)))
            assert rec["metrics"]["ate"] == pytest.approx(chosen_ate, rel=1e-4, abs=1e-5)
            assert rec["metrics_oracle"]["ate"] <= rec["metrics"]["ate"] + 1e-9
    x3 = json.loads((tmp_path / f"plan_{DATASET}_x3.json").read_text())["samples"]
    x6 = json.loads((tmp_path / f"plan_{DATASET}_x6.json").read_text())["samples"]
    for a, b in zip(x3, x6):  # x3 ranks the first 3 of the same 6 draws
        assert a["proposals"]["positions"] == b["proposals"]["positions"][:3]
        assert min(b["cost"]) <= min(a["cost"])


def test_policy_alone_plans_the_2s_horizon(smoke_world, policies, tmp_path):
    for kind in ("gnm", "nomad"):
        planner = pp.PolicyPlanner(policies[kind])
        (name,) = policy_alone(planner, smoke_world, DATASET, tmp_path / kind, limit=2, progress=False)
        doc = json.loads((tmp_path / kind / name).read_text())
        h = doc["horizons"]["2"]
        assert doc["mode"] == "policy" and h["frames"] == 8 and h["n"] == 2
        assert set(h["metrics"]) == {"ate", "rpe", "pos_err", "yaw_err"}
        assert all(len(r["plan"]["positions"]) == 8 for r in doc["samples"])
        again = policy_alone(planner, smoke_world, DATASET, tmp_path / kind, limit=2, progress=False)
        assert again[name]["samples"] == doc["samples"]  # resumed from the finished shards
    short = get_policy_config("gnm-tiny")  # 4 steps
    save_policy(tmp_path / "short", build_policy(short), short)
    with pytest.raises(ValueError, match="len_traj_pred = 8"):
        policy_alone(pp.PolicyPlanner(tmp_path / "short"), smoke_world, DATASET, tmp_path / "s", progress=False)


def test_cli_eval_plan_policy_and_propose(smoke_world, policies, tmp_path, capsys):
    from arforcing.cli import main
    from test_planning import save_tiny_checkpoint

    base = ["eval", "plan", "--data", str(smoke_world), "--dataset", DATASET, "--limit", "2", "--no-progress"]
    assert main(base + ["--policy", str(policies["gnm"]), "--out", str(tmp_path / "alone")]) == 0
    assert (tmp_path / "alone" / f"plan_{DATASET}_policy.json").is_file()
    assert "policy" in capsys.readouterr().out
    wm = save_tiny_checkpoint(tmp_path / "wm")
    args = base + ["--propose", str(policies["nomad"]), "--checkpoint", str(wm), "--samples", "2,4",
                   "--cost", "latent", "--repeats", "1", "--steps", "2", "--out", str(tmp_path / "ranked")]
    assert main(args) == 0
    doc = json.loads((tmp_path / "ranked" / f"plan_{DATASET}_x4.json").read_text())
    assert doc["model"]["checkpoint_sha256"] and doc["policy"]["kind"] == "nomad"
    assert all(len(r["cost"]) == 4 and r["chosen"] == int(np.argmin(r["cost"])) for r in doc["samples"])
    assert "--propose" in doc["command"]
    assert main(base + ["--propose", str(policies["nomad"]), "--out", str(tmp_path / "x")]) == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_policy_drives_closed_loop(smoke_world, policies, tmp_path):
    from arforcing.evaluation.closed_loop import ClosedLoopConfig, evaluate_closed_loop

    cfg = ClosedLoopConfig(goals_s=(2,), episodes=2, execute=4, budget_factor=1.0, seed=0)
    planner = pp.PolicyPlanner(policies["gnm"])
    doc = evaluate_closed_loop(planner, smoke_world, DATASET, tmp_path, cfg, progress=False)
    assert doc["model"]["kind"] == "gnm" and doc["cost"] is None and doc["horizons"]["2"]["n"] == 2
    for ep in doc["episodes"]:
        assert 1 <= ep["steps"] <= 8 and len(ep["positions"]) == ep["steps"] + 1
        assert ep["decisions"] == int(np.ceil(ep["steps"] / 4)) or ep["success"]


def test_cli_closed_loop_policy(smoke_world, policies, tmp_path, capsys):
    from arforcing.cli import main

    args = ["eval", "closed-loop", "--policy", str(policies["gnm"]), "--data", str(smoke_world), "--dataset", DATASET,
            "--goals", "2", "--episodes", "1", "--out", str(tmp_path), "--no-progress"]
    assert main(args) == 0
    doc = json.loads((tmp_path / f"closed_loop_{DATASET}.json").read_text())
    assert doc["model"]["name"] == "policy:gnm" and "--policy" in doc["command"]
    assert "closed-loop (policy) 2s (1 episodes)" in capsys.readouterr().out


def test_evaluate_world_policies_rows(smoke_world, policies, tmp_path):
    rows = evaluate_world_policies(dict(policies), smoke_world, [DATASET], tmp_path,
                                   world_model=_forward_sum_model(), samples=(2, 3), limit=2)
    assert list(rows[DATASET]) == ["GNM", "NoMaD", "NWM + NoMaD x2", "NWM + NoMaD x3"]
    for label, path in rows[DATASET].items():
        doc = json.loads(path.read_text())
        assert doc["schema"] == "arforcing.eval.plan/1" and doc["horizons"]["2"]["n"] == 2, label
