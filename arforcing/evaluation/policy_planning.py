"""Planning with navigation policies: `arforcing eval plan --policy RUN` and `--propose RUN --samples 16,32`.

Both run on the same planning index, samples and metrics as CEM planning
(`arforcing.evaluation.planning`): the context ends at frame t of each index entry, the goal is
the frame 8 steps ahead (2 s at 4 fps), and the plan's 8 poses are compared with the logged poses
of frames t+1..t+8 (ATE, RPE, PosErr, YawErr; spacing units, no alignment).

- `--policy RUN` (policy alone): GNM regresses its waypoints; NoMaD draws one sample. The policy
  reads its own K+1 context frames at its own size, clamped at frame 0 (GNM takes 6 frames where
  the index guarantees 4). The policy must predict at least 8 steps (the published GNM predicts
  5: train ours with len_traj_pred = 8).
- `--propose RUN --samples 16,32` (NoMaD proposals ranked by the world model, the paper's
  "NWM + NoMaD xN"): NoMaD draws max(N) trajectories per sample; each becomes per-step actions
  (`planning.parameterization.proposal_actions`), the world model (`--checkpoint`) rolls it out
  `--repeats` times, and the one whose final frame has the lowest cost to the goal image wins
  (`planning.cem.rank_proposals`, the same cost options as CEM). "xN" ranks the first N draws,
  so all N share one set of rollouts. Each N is written as its own planning JSON
  (`plan_<dataset>_x<N>.json`) next to the policy's own first draw and the oracle (best ATE).

Runs are resumable like CEM planning (`utils.resume.ResumeStore`). `PolicyPlanner.decide` is also the hook
with which a policy drives the closed-loop simulator (`evaluation.closed_loop`).
"""

from __future__ import annotations

import hashlib
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from arforcing.data.actions import relative_poses
from arforcing.data.format import DatasetPaths
from arforcing.data.registry import get_dataset
from arforcing.evaluation.planning import (
    SCHEMA,
    PlanEvalConfig,
    run_planning_eval,
    stable_identity,
    versions,
)
from arforcing.evaluation.planning_data import (
    DECISION_STRIDE, FramePlanningData, PlanningModel, PlanTask, check_compatible, load_planning_tasks,
)
from arforcing.metrics.trajectory import trajectory_metrics
from arforcing.planning.cem import CEMConfig, rank_proposals
from arforcing.planning.costs import build_cost
from arforcing.planning.parameterization import proposal_actions
from arforcing.policies import waypoints as wp
from arforcing.policies.checkpoint import load_policy
from arforcing.policies.data import PolicyFrames, image_to_policy
from arforcing.policies.gnm import imagenet_normalize
from arforcing.utils.io import atomic_write_json
from arforcing.utils.resume import ResumeStore

WORLD_CONTEXT = 4  # the world model's context frames (NWM's), which decide the planning index's valid samples


class PolicyPlanner:
    """A trained or imported policy as a planner: poses of the next steps from frames and a goal image."""

    def __init__(self, path: str | Path, *, which: str = "ema", device: str = "cpu"):
        self.model, self.config, self.directory = load_policy(path, which=which, device=device)
        self.device = torch.device(device)
        self.kind, self.context_size = self.config.kind, self.config.context_size
        weights = self.directory / f"{which}.safetensors"
        weights = weights if weights.is_file() else self.directory / "model.safetensors"
        self.identity = {"name": f"policy:{self.kind}", "checkpoint": str(path), "kind": self.kind, "which": which,
                         "weights_sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
                         "parameters": sum(p.numel() for p in self.model.parameters()),
                         "architecture": self.config.to_dict()}

    @torch.no_grad()
    def plan(self, obs: torch.Tensor, goal: torch.Tensor, n_samples: int, generator: torch.Generator
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, 3(K+1), H, W), goal (B, 3, H, W) in [-1, 1] -> positions (B, M, L, 2), yaw (B, M, L)
        in the current robot frame (spacing units, radians); M = 1 for GNM (deterministic)."""
        obs, goal = imagenet_normalize(obs.to(self.device)), imagenet_normalize(goal.to(self.device))
        if self.kind == "gnm":
            _, way = self.model(obs, goal)
            pos, yaw = wp.gnm_output_poses(way)
            return pos[:, None], yaw[:, None]
        cond = self.model.encode(obs, goal, torch.zeros(obs.shape[0], device=self.device))
        nd = self.model.sample_actions(cond, n_samples, generator)
        pos = wp.nomad_output_positions(nd, self.config.action_min, self.config.action_max)
        return pos, wp.heading_yaw(pos)

    def frames(self, images: list[np.ndarray]) -> torch.Tensor:
        """World frames (H, W, 3) uint8 -> (3 n, h, w) at the policy's size."""
        return torch.cat([image_to_policy(Image.fromarray(f), self.config.image_width, self.config.image_height)
                          for f in images], dim=0)

    def decide(self, frames: list[np.ndarray], goal_frame: np.ndarray, generator: torch.Generator
               ) -> tuple[np.ndarray, np.ndarray]:
        """Closed-loop hook: every frame observed so far (oldest first) and the goal image -> the next
        poses (L, 2), (L,) in the robot frame. Missing context repeats the first frame."""
        k = self.context_size
        ctx = [frames[max(0, len(frames) - 1 - k + i)] for i in range(k + 1)]
        pos, yaw = self.plan(self.frames(ctx)[None], self.frames([goal_frame])[None], 1, generator)
        return pos[0, 0].double().cpu().numpy(), yaw[0, 0].double().cpu().numpy()


def _metrics(pos: np.ndarray, yaw: np.ndarray, gt: np.ndarray) -> dict:
    return trajectory_metrics(pos, yaw[-1], gt[:, :2], gt[-1, 2]).to_dict()


def logged_poses(trajs, spec, t: PlanTask, h: int) -> np.ndarray:
    """(h, 3) logged poses of frames t+1..t+h in frame t (spacing units, wrapped yaw)."""
    tr = trajs[t.traj]
    return relative_poses(tr.position, tr.yaw, t.curr, list(range(t.curr + 1, t.curr + h + 1)), spec)


def _r(x) -> list:
    return np.round(np.asarray(x, dtype=np.float64), 6).tolist()


def _policy_inputs(planner: PolicyPlanner, frames: PolicyFrames, batch: list[PlanTask], h: int):
    obs = torch.stack([frames.stack(t.traj, wp.context_indices(t.curr, planner.context_size)) for t in batch])
    goal = torch.stack([frames.frame(t.traj, t.curr + h) for t in batch])
    return obs, goal


def evaluate_policy_plan(
    policy: PolicyPlanner, root: str | Path, dataset: str, out_dir: str | Path, *,
    world_model: PlanningModel | None = None, samples: tuple[int, ...] = (), cost: str = "lpips",
    repeats: int = 3, max_batch: int | None = None, seed: int = 0, batch_size: int = 1,
    split: str = "test", splits: str | None = None, index: str | None = None, limit: int | None = None,
    alexnet_weights: str | None = None, lpips_module=None, command: str | None = None, progress: bool = True,
) -> dict[str, dict]:
    """The policy alone (no `samples`) or NoMaD proposals ranked by `world_model` (`samples` = the
    N values); writes and returns {file name: planning JSON} (see the module docstring)."""
    propose = bool(samples)
    if propose and (world_model is None or policy.kind != "nomad"):
        raise ValueError("--propose needs a NoMaD policy and a world model (--checkpoint) to rank its samples")
    if propose and min(samples) < 1:
        raise ValueError(f"--samples must be positive, got {samples}")
    h = DECISION_STRIDE
    if policy.config.len_traj_pred < h:
        raise ValueError(f"{policy.directory}: the policy predicts {policy.config.len_traj_pred} steps, the 2 s "
                         f"horizon needs {h} (the published GNM predicts 5: train one with len_traj_pred = {h})")
    spec = get_dataset(dataset, root=root)
    paths = DatasetPaths(root, dataset, splits)
    k_index = world_model.context_size if propose else WORLD_CONTEXT  # the samples CEM planning would use
    tasks, trajs, info = load_planning_tasks(paths, k_index, split=split, index=index, limit=limit)
    tasks = [t for t in tasks if t.curr + h < trajs[t.traj].n_frames]
    frames = PolicyFrames(paths, policy.config.image_width, policy.config.image_height)
    n_draw = max(samples) if propose else 1
    config = PlanEvalConfig(horizons_s=(h / spec.fps,), param="policy", cost=cost if propose else "none",
                            cem=CEMConfig(max(n_draw, 1), 1, repeats, 1, max_batch), seed=seed,
                            batch_size=batch_size, context_size=policy.context_size, fps=spec.fps)
    fingerprint = {"schema": SCHEMA, "mode": "policy_proposals" if propose else "policy",
                   "policy": stable_identity(policy.identity), "samples": list(samples), "config": config.to_dict(),
                   "dataset": dataset, "index": info["source"]}
    planning_cost = data = None
    if propose:
        check_compatible(world_model, trajs, dataset)
        planning_cost = build_cost(cost, decode=partial(world_model.tokenizer.decode, size=world_model.image_size),
                                   alexnet_weights=alexnet_weights, device=world_model.device,
                                   lpips_module=lpips_module)
        data = FramePlanningData(trajs, spec, world_model, seed)
        fingerprint.update(model=stable_identity(world_model.identity), cost=planning_cost.name)
    name = f"plan_{dataset}" + ("_proposals" if propose else "_policy")
    store = ResumeStore(Path(out_dir) / f"{name}.work", fingerprint)

    def solve(batch: list[PlanTask], horizon: int, gen: torch.Generator) -> list[dict]:
        obs, goal = _policy_inputs(policy, frames, batch, horizon)
        pos, yaw = policy.plan(obs, goal, n_draw, gen)
        pos, yaw = pos[:, :, :horizon].double().cpu().numpy(), yaw[:, :, :horizon].double().cpu().numpy()
        out = []
        if propose:
            k = world_model.context_size
            actions = torch.as_tensor(proposal_actions(pos, yaw, spec), dtype=torch.float32, device=world_model.device)
            x_cond = torch.stack([data.latents(t.traj, list(range(t.curr - k + 1, t.curr + 1))) for t in batch])
            goal_repr = torch.cat([data.goals(planning_cost, t.traj, [t.curr + horizon]) for t in batch])
            ranked = rank_proposals(world_model.predict, planning_cost, x_cond.to(world_model.device),
                                    goal_repr.to(world_model.device), actions, repeats, gen, max_batch)
            costs = ranked.cost.cpu().numpy()
        for i, t in enumerate(batch):
            gt = logged_poses(trajs, spec, t, horizon)
            per = [_metrics(pos[i, j], yaw[i, j], gt) for j in range(pos.shape[1])]
            rec = {"index": t.index, "traj": t.traj, "curr": t.curr, "frames": horizon, "metrics": per[0],
                   "plan": {"positions": _r(pos[i, 0]), "yaw": _r(yaw[i, 0])},
                   "gt": {"positions": _r(gt[:, :2]), "yaw": _r(gt[:, 2])}}
            if propose:
                rec["cost"] = _r(costs[i])
                rec["proposals"] = {"positions": _r(pos[i]), "yaw": _r(yaw[i])}
                for n in samples:
                    chosen = int(np.argmin(costs[i, :n]))
                    rec[f"chosen_x{n}"], rec[f"metrics_x{n}"] = chosen, per[chosen]
                    rec[f"metrics_oracle_x{n}"] = min(per[:n], key=lambda m: m["ate"])  # best ATE of the N
            out.append(rec)
        return out

    groups = ("metrics",) + tuple(g for n in samples for g in (f"metrics_x{n}", f"metrics_oracle_x{n}"))
    device = world_model.device if propose else policy.device
    summary = run_planning_eval(solve, {h: tasks}, config, store, device=device, metric_groups=groups,
                                progress=progress)
    records = [store.records[f"h{h}/{t.index}"] for t in tasks]
    base = {"schema": SCHEMA, "dataset": {"name": dataset, **spec.to_dict()}, "policy": policy.identity,
            "config": config.to_dict(), "index": info,
            "seeds": {"seed": seed, "per_batch_generator": "sha256(seed:frames:first_index) -> torch.Generator",
                      "bootstrap_seed": seed},
            "command": command, "versions": versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    for entry in summary.values():
        entry.pop("decisions", None)
        entry["n_excluded"] = info["n_samples"] - len(tasks)
    results = {}
    if not propose:
        results[f"{name}.json"] = {**base, "mode": "policy", "model": policy.identity, "cost": None,
                                   "horizons": summary, "samples": records}
    for n in samples:
        horizons = {s: {**{k: v for k, v in e.items() if not k.startswith("metrics")}, "metrics": e[f"metrics_x{n}"],
                        "metrics_policy": e["metrics"], "metrics_oracle": e[f"metrics_oracle_x{n}"]}
                    for s, e in summary.items()}
        results[f"plan_{dataset}_x{n}.json"] = {
            **base, "mode": "policy_proposals", "n_proposals": n, "model": world_model.identity,
            "cost": {"name": planning_cost.name, "source": planning_cost.source}, "horizons": horizons,
            "samples": [{**{k: v for k, v in r.items() if not k.startswith(("metrics", "chosen"))},
                         "cost": r["cost"][:n], "chosen": r[f"chosen_x{n}"], "metrics": r[f"metrics_x{n}"],
                         "proposals": {k: v[:n] for k, v in r["proposals"].items()},
                         "metrics_policy": r["metrics"], "metrics_oracle": r[f"metrics_oracle_x{n}"]}
                        for r in records]}
    for file, doc in results.items():
        atomic_write_json(Path(out_dir) / file, doc)
    return results


def evaluate_policy_closed_loop(policy: PolicyPlanner, root: str | Path, dataset: str, out_dir: str | Path, cfg, **kw
                                ) -> dict:
    """Closed loop in the embedded world with the policy driving (`closed_loop.evaluate_closed_loop`)."""
    from arforcing.evaluation.closed_loop import evaluate_closed_loop

    return evaluate_closed_loop(None, root, dataset, out_dir, cfg, driver=policy, **kw)
