"""Open-loop and closed-loop evaluation take any `Planner`: a toy one that drives straight ahead."""

from __future__ import annotations

import json

import numpy as np

from arforcing.evaluation import closed_loop as cl
from arforcing.evaluation import planning as ep
from arforcing.planning.planner import Plan, Planner, PlanningInput
from test_planning import make_toy_dataset


class StraightAhead(Planner):
    """One spacing unit forward per step, whatever it sees; remembers what it was shown."""

    mode = "straight"
    identity = {"name": "straight-ahead"}
    context_size = 2

    def __init__(self):
        self.seen: list[tuple[int, int, int]] = []  # (frames read, goals, horizon) per observation

    def plan(self, inp: PlanningInput) -> list[Plan]:
        plans = []
        for obs in inp.observations:
            frames, goals = obs.frames(self.context_size), obs.goals()
            assert all(f.dtype == np.uint8 and f.ndim == 3 for f in frames + goals)
            self.seen.append((len(frames), len(goals), inp.horizon))
            x = np.arange(1, inp.horizon + 1, dtype=np.float64)
            plans.append(Plan(np.stack([x, np.zeros_like(x)], 1), np.zeros(inp.horizon), extras={"note": "toy"}))
        return plans


def test_a_toy_planner_runs_open_loop(tmp_path):
    make_toy_dataset(tmp_path)
    planner = StraightAhead()
    out = ep.evaluate_plan(planner, tmp_path, "toy", tmp_path / "out", ep.PlanEvalConfig(horizons_s=(2, 4)), limit=3,
                           progress=False)
    doc = json.loads((tmp_path / "out" / "plan_toy.json").read_text())
    assert doc == json.loads(json.dumps(out)) and doc["mode"] == "straight" and doc["cost"] is None
    assert doc["config"]["context_size"] == 2 and doc["model"] == {"name": "straight-ahead"}
    assert sorted(set(planner.seen)) == [(2, 1, 8), (2, 2, 16)]  # one goal per 8-frame stride
    for rec in doc["samples"]:
        assert rec["note"] == "toy" and rec["plan"]["positions"][-1] == [rec["frames"], 0.0]
        gt = np.asarray(rec["gt"]["positions"])
        plan = np.asarray(rec["plan"]["positions"])
        ate = np.sqrt(np.mean(np.sum((plan - gt) ** 2, axis=1)))
        assert abs(rec["metrics"]["ate"] - ate) < 1e-4  # scored against the logged poses
    assert doc["horizons"]["2"]["n"] == 3 and "decisions" not in doc["horizons"]["2"]


def test_a_toy_planner_drives_closed_loop(smoke_world, tmp_path):
    planner = StraightAhead()
    cfg = cl.ClosedLoopConfig(goals_s=(2,), episodes=2, execute=4, budget_factor=1.0, seed=0)
    doc = cl.evaluate_closed_loop(planner, smoke_world, "world_office", tmp_path, cfg, progress=False)
    assert doc["model"] == {"name": "straight-ahead"} and doc["cost"] is None and doc["horizons"]["2"]["n"] == 2
    assert set(planner.seen) == {(2, 1, 8)}
    for rec in doc["episodes"]:
        steps = np.linalg.norm(np.diff(np.asarray(rec["positions"]), axis=0), axis=1)
        assert rec["steps"] == 8 or rec["success"]
        assert (steps <= 1 + 1e-6).all()  # one unit per step, less only against a wall
        assert rec["decisions"] == int(np.ceil(rec["steps"] / 4))
    assert doc["config"]["execute"] == 4
