"""Closed-loop planning in the embedded world (tiny world, tiny CDiT, latent cost)."""

import json
import math

import numpy as np
import pytest
import torch

from arforcing.evaluation import closed_loop as cl
from arforcing.evaluation.planning import cem_planner
from arforcing.planning.cem import CEMConfig, CEMPlanner
from arforcing.planning.parameterization import PlanPrior, get_parameterization, plan_prior
from test_planning import make_toy_dataset, tiny_planning_model

DATASET = "world_office"


CFG = cl.ClosedLoopConfig(goals_s=(2, 4), episodes=2, execute=8, budget_factor=1.5, seed=1)


def small_cem(model, root, dataset=DATASET):
    """CEM with 6 candidates, 2 elites, 1 repeat under the weight-free latent cost."""
    return cem_planner(model, dataset, root=root, cost="latent", cem=CEMConfig(6, 2, 1, 1))


def test_closed_loop_end_to_end_and_resume(smoke_world, tmp_path):
    calls = []
    model = small_cem(tiny_planning_model(calls=calls), smoke_world)
    out = cl.evaluate_closed_loop(model, smoke_world, DATASET, tmp_path, CFG, progress=False)
    doc = json.loads((tmp_path / f"closed_loop_{DATASET}.json").read_text())
    assert doc["schema"] == "arforcing.eval.closed_loop/1" and doc == json.loads(json.dumps(out))
    assert set(doc["horizons"]) == {"2", "4"}  # goal distances in seconds
    g2 = doc["horizons"]["2"]
    assert g2["goal_frames"] == 8 and g2["n"] == 2
    assert set(g2["metrics"]) == {"success", "spl", "final_dist", "final_yaw_err", "collisions"}
    for ep in doc["episodes"]:
        m = ep["metrics"]
        assert m["success"] in (0.0, 1.0) and 0.0 <= m["spl"] <= m["success"] + 1e-12
        assert m["final_dist"] >= 0 and 0 <= m["final_yaw_err"] <= math.pi
        assert 1 <= ep["steps"] <= ep["budget"] == math.ceil(1.5 * ep["goal_frames"])
        assert len(ep["positions"]) == len(ep["yaw"]) == ep["steps"] + 1 and ep["positions"][0] == [0.0, 0.0]
        assert len(ep["reference_positions"]) == ep["goal_frames"] + 1
        assert ep["goal"][:2] == ep["reference_positions"][-1] and ep["success"] == bool(m["success"])
        # every decision is one CEM batch of 6 candidates x 1 repeat, 8 steps
        assert ep["decisions"] == math.ceil(ep["steps"] / 8) or m["success"] == 1.0
    assert len(calls) == sum(ep["decisions"] for ep in doc["episodes"])
    calls.clear()
    again = cl.evaluate_closed_loop(model, smoke_world, DATASET, tmp_path, CFG, progress=False)
    assert calls == [] and again["episodes"] == out["episodes"]


def test_executed_motion_follows_the_plan(smoke_world):
    """With a zero-spread prior every candidate is the mean: one spacing unit straight ahead per
    step, so each executed step moves the robot exactly one unit unless it hit a wall."""
    world_for = cl.world_factory_for(smoke_world, DATASET)
    from arforcing.data.format import DatasetPaths
    from arforcing.evaluation.planning import split_trajectories
    from arforcing.planning.costs import LatentMSECost

    trajs = split_trajectories(DatasetPaths(smoke_world, DATASET), "test")
    name = next(iter(trajs))
    ep = cl.Episode(0, name, 3, 16)
    prior = plan_prior("unknown")
    prior = PlanPrior(prior.mean, (0.0, 0.0, 0.0))
    cfg = cl.ClosedLoopConfig(goals_s=(4,), execute=4, budget_factor=0.5)
    world = world_for(name)
    planner = CEMPlanner(tiny_planning_model(), LatentMSECost(), CEMConfig(3, 2, 1, 1),
                         get_parameterization("nwm", cl.DECISION_STEPS, world.spec), prior)
    rec = cl.run_episode(world, planner, cfg, ep, trajs[name], torch.Generator().manual_seed(0))
    driven = np.column_stack([rec["positions"], rec["yaw"]])
    assert rec["steps"] == 8 and rec["decisions"] == 2
    steps = np.linalg.norm(np.diff(driven[:, :2], axis=0), axis=1)
    if rec["metrics"]["collisions"] == 0:
        np.testing.assert_allclose(steps, 1.0, atol=1e-6)
        np.testing.assert_allclose(driven[:, 2], 0.0, atol=1e-6)  # straight: heading unchanged
        np.testing.assert_allclose(driven[-1, :2], [8.0, 0.0], atol=1e-6)
    else:
        assert (steps <= 1.0 + 1e-6).all()
    assert rec["path_length"] == pytest.approx(steps.sum(), abs=1e-5)


def test_episode_selection_is_reproducible(smoke_world):
    from arforcing.data.format import DatasetPaths
    from arforcing.evaluation.planning import split_trajectories

    trajs = split_trajectories(DatasetPaths(smoke_world, DATASET), "test")
    a = cl.select_episodes(trajs, 16, 3, 4, seed=0)
    assert a == cl.select_episodes(trajs, 16, 3, 4, seed=0) and len(a) == 3
    assert all(3 <= e.start and e.start + 16 < trajs[e.traj].n_frames for e in a)
    assert cl.select_episodes(trajs, 16, 3, 4, seed=1) != a
    assert cl.select_episodes(trajs, 100, 3, 4, seed=0) == []


def test_closed_loop_bad_input(smoke_world, tmp_path):
    make_toy_dataset(tmp_path)  # a dataset in the format, but not made by the world generator
    with pytest.raises(FileNotFoundError, match="world generate"):
        cl.evaluate_closed_loop(small_cem(tiny_planning_model(), tmp_path, "toy"), tmp_path, "toy", tmp_path / "o",
                                CFG, progress=False)
    with pytest.raises(ValueError, match="execute must be in 1..8"):
        cl.ClosedLoopConfig(execute=9)
    with pytest.raises(ValueError, match="smaller than the checkpoint's 64x64"):
        cl.evaluate_closed_loop(small_cem(tiny_planning_model(image_size=64), smoke_world), smoke_world, DATASET,
                                tmp_path / "o", CFG, progress=False)


def test_cli_eval_closed_loop(smoke_world, tmp_path, capsys):
    from arforcing.cli import main
    from test_planning import save_tiny_checkpoint

    ckpt = save_tiny_checkpoint(tmp_path / "ckpt")
    args = ["eval", "closed-loop", "--checkpoint", str(ckpt), "--data", str(smoke_world), "--dataset", DATASET,
            "--out", str(tmp_path / "out"), "--cost", "latent", "--candidates", "4", "--elites", "2",
            "--repeats", "1", "--goals", "2", "--episodes", "1", "--steps", "2", "--no-progress"]
    assert main(args) == 0
    doc = json.loads((tmp_path / "out" / f"closed_loop_{DATASET}.json").read_text())
    assert doc["horizons"]["2"]["n"] == 1 and doc["config"]["execute"] == 8
    assert "closed-loop 2s (1 episodes)" in capsys.readouterr().out
    assert main(args[:-1] + ["--execute", "0", "--no-progress"]) == 2
    assert "execute must be in 1..8" in capsys.readouterr().err
