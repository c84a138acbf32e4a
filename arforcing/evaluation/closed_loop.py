"""Closed-loop planning in the embedded world -- `arforcing eval closed-loop`.

Open-loop ATE/RPE score a plan against a logged path; they cannot say whether a robot driven by
the planner gets anywhere. Here the world is a simulator (`arforcing.world.sim.World`): the robot
starts at a pose of a held-out (test split) trajectory, the goal is the pose k frames later on the
same trajectory (so it is reachable, and the logged path is a reference route), and

    observe the true frames -> plan 8 steps towards the goal image (any `Planner`: CEM with the
    world model, a policy, proposals ranked by a world model) -> execute the first `execute`
    steps in the world -> observe the rendered frames -> re-plan ...

until the goal is reached (position within `pos_tol` spacing units and yaw within `yaw_tol`
radians, checked after every step) or the step budget (`budget_factor` x k) runs out. The goal
image is the world's rendering at the goal pose; a world-model planner scores against it with the
same terminal cost as open-loop planning, so far goals are reached by repeated short decisions.

Per goal distance (2, 4, 8, 16 s = 8, 16, 32, 64 frames at 4 fps) it reports the success rate,
SPL (success weighted by path length, Anderson et al. 2018: S * l / max(p, l) with l the
reference path length -- the logged trajectory's, a feasible route -- and p the driven length),
the final distance to the goal and collisions, each with a bootstrap 95% CI. The command line is
`arforcing.commands._eval_plan`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from arforcing.data.format import DatasetPaths, Trajectory
from arforcing.data.registry import get_dataset
from arforcing.evaluation.planning import (
    horizon_frames,
    seed_for,
    split_trajectories,
    stable_identity,
    summarize,
    versions,
)
from arforcing.evaluation.sharding import current_shard
from arforcing.metrics.trajectory import wrap_angle
from arforcing.planning.planner import Observation, Planner, PlanningInput, model_images
from arforcing.utils.io import atomic_write_json
from arforcing.utils.resume import ResumeStore

SCHEMA = "arforcing.eval.closed_loop/1"
DECISION_STEPS = 8  # planning horizon per decision (frames), as in open-loop planning


@dataclass(frozen=True)
class ClosedLoopConfig:
    """What the evaluation fixes (goes into the JSON's config, with the planner's `settings()`)."""

    goals_s: tuple[float, ...] = (2, 4, 8, 16)
    episodes: int = 8  # per goal distance
    execute: int = 8  # planned steps executed before re-planning (1..8)
    budget_factor: float = 2.0  # step budget = ceil(budget_factor * goal frames)
    pos_tol: float = 2.0  # spacing units
    yaw_tol: float = math.pi / 6  # radians
    seed: int = 0
    context_size: int = 4
    fps: float = 4.0

    def __post_init__(self) -> None:
        if not 1 <= self.execute <= DECISION_STEPS:
            raise ValueError(f"execute must be in 1..{DECISION_STEPS} (steps of an {DECISION_STEPS}-step plan), "
                             f"got {self.execute}")
        if self.episodes < 1 or self.budget_factor <= 0 or self.pos_tol <= 0 or self.yaw_tol <= 0:
            raise ValueError(f"episodes, budget_factor, pos_tol and yaw_tol must be positive: {self}")

    def to_dict(self, settings: dict) -> dict:
        """The config as recorded: the episode rules, then how the planner plans, then the rest."""
        out = {**asdict(self), "goals_s": list(self.goals_s)}
        keys = list(out)
        cut = keys.index("seed")
        return {**{k: out[k] for k in keys[:cut]}, **settings, **{k: out[k] for k in keys[cut:]}}


@dataclass(frozen=True)
class Episode:
    """Start at frame `start` of `traj`, goal = its pose `goal_frames` frames later."""

    index: int
    traj: str
    start: int
    goal_frames: int


def select_episodes(trajs: dict[str, Trajectory], goal_frames: int, n: int, context_size: int,
                    seed: int) -> list[Episode]:
    """`n` (start, goal) pairs drawn without replacement from every valid start of every trajectory
    (all of them when there are fewer), reproducibly from (seed, goal_frames)."""
    pairs = [(name, s) for name, t in trajs.items() for s in range(context_size - 1, t.n_frames - goal_frames)]
    if not pairs:
        return []
    rng = np.random.default_rng([seed, goal_frames])
    pick = np.sort(rng.choice(len(pairs), size=min(n, len(pairs)), replace=False))
    return [Episode(i, pairs[p][0], pairs[p][1], goal_frames) for i, p in enumerate(pick)]


def _pose(traj: Trajectory, i: int) -> np.ndarray:
    return np.array([traj.position[i, 0], traj.position[i, 1], traj.yaw[i]], dtype=np.float64)


def _in_frame(origin: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """`pose` expressed in the frame of `origin` (both [x, y, yaw])."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    d = pose[:2] - origin[:2]
    return np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c, float(wrap_angle(pose[2] - origin[2]))])


class EpisodeObservation(Observation):
    """What a planner sees at a decision of an episode: every frame observed so far (`seen`, which
    grows as the robot moves) and the goal rendering. Each frame is encoded once, when first asked
    for, in the order observed; the k-th encoding of an episode (the goal's included) is seeded by
    sha256(seed:observe:k), so a planner that asks in the same order gets the same latents."""

    def __init__(self, seen: list[np.ndarray], goal: np.ndarray, seed: int):
        super().__init__([], [goal], seed=seed)
        self._frames = seen  # the list itself: the episode appends what the robot observes
        self._encoded: list[torch.Tensor] = []
        self._goal_latent: torch.Tensor | None = None
        self._calls = 0

    def _encode(self, tokenizer, size: int, frame: np.ndarray, device) -> torch.Tensor:
        self._calls += 1
        gen = torch.Generator().manual_seed(seed_for(self.seed, "observe", self._calls))
        return tokenizer.encode(model_images([frame], size, device), generator=gen)[0]

    def latents(self, tokenizer, size: int, n: int, device) -> torch.Tensor:
        while len(self._encoded) < len(self._frames):
            self._encoded.append(self._encode(tokenizer, size, self._frames[len(self._encoded)], device))
        return torch.stack([self._encoded[max(0, len(self._encoded) - n + i)] for i in range(n)])

    def goal_latents(self, tokenizer, size: int, n: int, device) -> torch.Tensor:
        if self._goal_latent is None:
            self._goal_latent = self._encode(tokenizer, size, self._goals[0], device)
        return self._goal_latent[None]


def run_episode(world, planner: Planner, cfg: ClosedLoopConfig, episode: Episode, traj: Trajectory,
                generator: torch.Generator) -> dict:
    """Drive one episode in `world` with `planner` (see module doc); returns its record. Poses
    (`positions`/`yaw` driven, `reference_*` the logged route, `goal` [x, y, yaw]) are in spacing
    units in the frame of the start pose."""
    spacing = world.spacing
    k, K = episode.goal_frames, cfg.context_size
    start, goal = _pose(traj, episode.start), _pose(traj, episode.start + k)
    goal_frame = world.render(goal)
    frame, pose = world.reset(start_pose=start)
    seen = [world.render(_pose(traj, i)) for i in range(max(0, episode.start - K + 1), episode.start)] + [frame]
    obs = EpisodeObservation(seen, goal_frame, seed_for(cfg.seed, "episode", k, episode.index))
    budget = math.ceil(cfg.budget_factor * k)
    driven, collisions, decisions, steps = [pose.copy()], 0, 0, 0
    reached = world.goal_reached(pose, goal, cfg.pos_tol * spacing, cfg.yaw_tol)
    while not reached and steps < budget:
        (plan,) = planner.plan(PlanningInput([obs], DECISION_STEPS, generator, extras=False))
        decisions += 1
        planned = [np.zeros(3)] + [np.array([*p, y]) for p, y in zip(plan.positions, plan.yaw)]
        for j in range(1, min(cfg.execute, len(planned) - 1) + 1):
            step = _in_frame(planned[j - 1], planned[j])  # planned motion in the robot's current frame
            frame, pose, collided = world.step(step, normalized=False)
            collisions += int(collided)
            steps += 1
            driven.append(pose.copy())
            seen.append(frame)
            reached = world.goal_reached(pose, goal, cfg.pos_tol * spacing, cfg.yaw_tol)
            if reached or steps >= budget:
                break
    driven_arr = np.stack(driven)
    path = float(np.linalg.norm(np.diff(driven_arr[:, :2], axis=0), axis=1).sum()) / spacing
    seg = traj.position[episode.start : episode.start + k + 1]
    reference = float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()) / spacing
    final = _in_frame(goal, pose)
    success = float(reached)
    units = np.array([spacing, spacing, 1.0])
    driven_local = np.stack([_in_frame(start, p) for p in driven_arr]) / units
    ref_local = np.stack([_in_frame(start, _pose(traj, i))
                          for i in range(episode.start, episode.start + k + 1)]) / units
    return {
        "index": episode.index, "traj": episode.traj, "start": episode.start, "goal_frames": k,
        "success": bool(reached),
        "metrics": {
            "success": success,
            "spl": success * reference / max(path, reference) if max(path, reference) > 0 else success,
            "final_dist": float(np.hypot(final[0], final[1])) / spacing,
            "final_yaw_err": abs(float(final[2])),
            "collisions": float(collisions),
        },
        "steps": steps, "budget": budget, "decisions": decisions, "path_length": round(path, 6),
        "reference_length": round(reference, 6),
        "positions": _r(driven_local[:, :2]), "yaw": _r(driven_local[:, 2]),
        "reference_positions": _r(ref_local[:, :2]), "reference_yaw": _r(ref_local[:, 2]),
        "goal": _r(ref_local[-1]),
    }


def _r(x: np.ndarray) -> list:
    return np.round(x, 6).tolist()


def world_factory_for(root: str | Path, dataset: str) -> Callable[[str], object]:
    """traj name -> the `World` it was recorded in (maps from ROOT/world, one World per layout)."""
    import json

    from arforcing.world.sim import World

    manifest_path = Path(root) / "world" / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{manifest_path}: closed-loop evaluation needs the embedded world's simulator; "
                                f"dataset {dataset!r} under {root} was not made by `arforcing world generate`")
    envs = json.loads(manifest_path.read_text())["envs"]
    if dataset not in envs:
        raise ValueError(f"{manifest_path}: no world environment {dataset!r}; has {sorted(envs)}")
    layout_of, worlds = envs[dataset].get("layout_of", {}), {}

    def world_for(traj: str):
        if traj not in layout_of:
            raise ValueError(f"{manifest_path}: trajectory {traj!r} has no recorded layout")
        k = int(layout_of[traj])
        if k not in worlds:
            worlds[k] = World.from_root(root, dataset, layout_index=k)
        return worlds[k]

    return world_for


def evaluate_closed_loop(
    planner: Planner, root: str | Path, dataset: str, out_dir: str | Path, cfg: ClosedLoopConfig, *,
    splits: str | None = None, split: str = "test", world_for: Callable[[str], object] | None = None,
    command: str | None = None, progress: bool = True,
) -> dict:
    """Closed-loop evaluation of `planner`; writes and returns `OUT/closed_loop_<dataset>.json`
    (docs/planning.md)."""
    from tqdm import tqdm

    spec = get_dataset(dataset, root=root)
    cfg = replace(cfg, context_size=planner.context_size, fps=spec.fps)
    frames = {s: horizon_frames(s, spec.fps, stride=1) for s in cfg.goals_s}
    trajs = split_trajectories(DatasetPaths(root, dataset, splits), split)
    world_for = world_for or world_factory_for(root, dataset)
    height, width = world_for(next(iter(trajs))).render(_pose(next(iter(trajs.values())), 0)).shape[:2]
    planner.check_frames(width, height, "the world's rendered")
    cost, settings = planner.cost, planner.settings()
    episodes = {k: select_episodes(trajs, k, cfg.episodes, cfg.context_size, cfg.seed) for k in frames.values()}
    fingerprint = {"schema": SCHEMA, "model": stable_identity(planner.identity), "config": cfg.to_dict(settings),
                   "dataset": dataset, "split": split, "cost": cost.name if cost else None}
    store = ResumeStore(Path(out_dir) / f"closed_loop_{dataset}.work", fingerprint)
    shard = current_shard()  # under torchrun episode number j is rank j mod world_size's
    total = sum(len(v) for v in episodes.values())
    done = sum(f"k{k}/{e.index}" in store for k, es in episodes.items() for e in es)
    bar = tqdm(total=total, initial=done, desc="closed-loop", unit="episode", disable=not (progress and shard.is_main),
               dynamic_ncols=True)
    unit = -1
    try:
        for k, eps in episodes.items():
            for e in eps:
                unit += 1
                key = f"k{k}/{e.index}"
                if not shard.owns(unit) or key in store:
                    continue
                gen = torch.Generator(device=planner.device).manual_seed(seed_for(cfg.seed, "closed_loop", k, e.index))
                store.add({key: run_episode(world_for(e.traj), planner, cfg, e, trajs[e.traj], gen)})
                bar.update(1)
    finally:
        bar.close()
    if shard.active:
        shard.barrier()
        store.reload()
    summary = {}
    for s, k in frames.items():
        recs = [store.records[f"k{k}/{e.index}"] for e in episodes[k]]
        names = recs[0]["metrics"].keys() if recs else ()
        summary[f"{s:g}"] = {"goal_frames": k, "n": len(recs),
                             "mean_steps": float(np.mean([r["steps"] for r in recs])) if recs else None,
                             "metrics": summarize({n: [r["metrics"][n] for r in recs] for n in names}, cfg.seed)}
    out = {
        "schema": SCHEMA, "dataset": {"name": dataset, **spec.to_dict()}, "split": split, "model": planner.identity,
        "config": cfg.to_dict(settings), "cost": {"name": cost.name, "source": cost.source} if cost else None,
        "horizons": summary,
        "seeds": {"seed": cfg.seed, "episodes": "numpy default_rng([seed, goal_frames]) choice",
                  "per_episode_generator": "sha256(seed:closed_loop:goal_frames:index) -> torch.Generator"},
        "command": command, "versions": versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "episodes": [store.records[f"k{k}/{e.index}"] for k, es in episodes.items() for e in es],
    }
    if shard.is_main:
        atomic_write_json(Path(out_dir) / f"closed_loop_{dataset}.json", out)
    shard.barrier()
    return out
