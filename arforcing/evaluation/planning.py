"""Open-loop planning evaluation (paper: Trajectory Planning, Tables 4-5) -- `arforcing eval plan`.

For every sample of the dataset's planning index (`navigation_eval.pkl`: context ends at frame t,
4 context frames) and every horizon H = 4*s frames (s = 2, 4, 8, 16 seconds at 4 fps), the CEM
planner picks actions with the world model in the loop and the planned poses are compared with the
ground truth poses of frames t+1..t+H (ATE, RPE, PosErr, YawErr; `arforcing.metrics.trajectory`).

Longer horizons chain decisions: a decision plans 8 frames towards the ground-truth frame 8 frames
ahead (the paper's "goal at +8, one decision per 8-frame stride"); decision j (j = 1..H/8) starts
from the context the previous decision left *in imagination* -- the world model's rollout of the
chosen actions -- and targets the frame at t+8j; its poses are composed onto the end pose of
decision j-1. So a 16 s plan is 8 decisions with no real observation after t: the model's own
predictions feed every later decision, exactly the regime where rollout drift matters.

With `--proposals FILE` the planner does not search: it scores given candidate trajectories (e.g.
NoMaD samples, the paper's "NWM + NoMaD xN") by the same cost and reports the chosen one's metrics
(`load_proposals` documents the file format; see also docs/planning.md).

Runs are resumable: every finished batch of samples is written atomically as a shard under
`OUT/plan_<dataset>.work/`, next to a fingerprint of the run's configuration (`run.json`); a rerun
with the same configuration skips what is there, a different configuration is refused.

The samples, frames and model interface are in `planning_data`; the command line (`eval plan`,
`eval closed-loop`) is `arforcing.commands._eval_plan`, which imports this module only when a command runs.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from arforcing.data.format import DataFormatError, DatasetPaths
from arforcing.data.registry import DatasetSpec, get_dataset
from arforcing.evaluation.planning_data import (
    DECISION_STRIDE,
    FramePlanningData,
    PlanningData,
    PlanningModel,
    PlanTask,
    check_compatible,
    evenly_spaced,
    horizon_frames,
    load_planning_tasks,
    seed_for,
    split_trajectories,
)
from arforcing.evaluation.sharding import current_shard
from arforcing.evaluation.stats import bootstrap_means
from arforcing.metrics.trajectory import trajectory_metrics
from arforcing.planning.cem import CEMConfig, Predictor, plan_open_loop, rank_proposals
from arforcing.planning.costs import PlanningCost, build_cost
from arforcing.planning.parameterization import (
    Parameterization,
    PlanPrior,
    Proposals,
    get_parameterization,
    load_proposals,
    plan_prior,
    proposal_actions,
)
from arforcing.utils.io import atomic_write_json
from arforcing.utils.resume import ResumeStore

DEFAULT_HORIZONS_S = (2, 4, 8, 16)


# ============================================================================ the evaluation run
@dataclass(frozen=True)
class PlanEvalConfig:
    """Everything that determines the numbers of an open-loop planning run (goes into the JSON)."""

    horizons_s: tuple[float, ...] = DEFAULT_HORIZONS_S
    param: str = "nwm"
    cost: str = "lpips"
    cem: CEMConfig = CEMConfig()
    prior: PlanPrior | None = None
    seed: int = 0
    batch_size: int = 1
    context_size: int = 4
    fps: float = 4.0

    def to_dict(self) -> dict:
        out = asdict(self)
        out["horizons_s"] = list(self.horizons_s)
        return out


def stable_identity(identity: dict) -> dict:
    """A checkpoint identity without how its path was spelled (the weights hash identifies it)."""
    return {k: v for k, v in identity.items() if k not in ("checkpoint", "weights_file", "label")}


def summarize(values: dict[str, list[float]], seed: int) -> dict:
    out = {}
    for name, vals in values.items():
        finite = [v for v in vals if v is not None and np.isfinite(v)]
        out[name] = bootstrap_means(np.asarray(finite), seed=seed)[0].to_dict() if finite else None
    return out


def _metrics(plan_pos: np.ndarray, plan_yaw: np.ndarray, gt: np.ndarray) -> dict:
    return trajectory_metrics(plan_pos, plan_yaw[-1], gt[:, :2], gt[-1, 2]).to_dict()


def _rounded(x: np.ndarray) -> list:
    return np.round(np.asarray(x, dtype=np.float64), 6).tolist()


Solver = Callable[[list[PlanTask], int, torch.Generator], list[dict]]


def run_planning_eval(
    solve: Solver,
    tasks_by_horizon: dict[int, list[PlanTask]],
    config: PlanEvalConfig,
    store: ResumeStore,
    *,
    device: torch.device,
    metric_groups: tuple[str, ...] = ("metrics",),
    progress: bool = True,
) -> dict[str, dict]:
    """Run `solve(batch, H, generator) -> records` over every not-yet-finished batch; return the
    per-horizon summary {str(seconds): {...}} built from all records (old and new).

    Batches are consecutive runs of `config.batch_size` tasks of one horizon; a batch's generator
    is seeded from (seed, H, first index), so a resumed run computes what an uninterrupted one would.
    Under torchrun, batch number j (counted over all horizons) is rank j mod world_size's
    (evaluation.sharding); every rank then summarises all records.
    """
    shard = current_shard()
    total = sum(len(t) for t in tasks_by_horizon.values())
    done = sum(f"h{h}/{t.index}" in store for h, ts in tasks_by_horizon.items() for t in ts)
    bar = tqdm(total=total, initial=done, desc="plan", unit="sample", disable=not (progress and shard.is_main),
               dynamic_ncols=True)
    unit = -1
    try:
        for h, tasks in tasks_by_horizon.items():
            for start in range(0, len(tasks), config.batch_size):
                unit += 1
                batch = tasks[start : start + config.batch_size]
                keys = [f"h{h}/{t.index}" for t in batch]
                if not shard.owns(unit) or all(k in store for k in keys):
                    continue
                gen = torch.Generator(device=device).manual_seed(seed_for(config.seed, h, batch[0].index))
                store.add(dict(zip(keys, solve(batch, h, gen))))
                bar.update(len(batch))
    finally:
        bar.close()
    if shard.active:
        shard.barrier()
        store.reload()
    summary = {}
    for h, tasks in tasks_by_horizon.items():
        recs = [store.records[f"h{h}/{t.index}"] for t in tasks if f"h{h}/{t.index}" in store]
        entry: dict = {"frames": h, "decisions": h // DECISION_STRIDE, "n": len(recs)}
        for group in metric_groups:
            names = recs[0][group].keys() if recs else ()
            entry[group] = summarize({n: [r[group][n] for r in recs] for n in names}, config.seed)
        summary[f"{h / config.fps:g}"] = entry
    return summary


def cem_solver(
    predict: Predictor, cost: PlanningCost, param_factory: Callable[[int], Parameterization],
    data: PlanningData, config: PlanEvalConfig, prior: PlanPrior, device: torch.device,
) -> Solver:
    """Solver for `run_planning_eval`: chained CEM decisions (`plan_open_loop`) per batch."""
    k = config.context_size

    def solve(batch: list[PlanTask], h: int, gen: torch.Generator) -> list[dict]:
        m = h // DECISION_STRIDE
        x_cond = torch.stack([data.latents(t.traj, list(range(t.curr - k + 1, t.curr + 1))) for t in batch]).to(device)
        goal_idx = [[t.curr + DECISION_STRIDE * (j + 1) for j in range(m)] for t in batch]
        goals = torch.stack([data.goals(cost, t.traj, g) for t, g in zip(batch, goal_idx)]).to(device)
        plan = plan_open_loop(predict, cost, param_factory(DECISION_STRIDE), config.cem, x_cond, goals, prior, gen)
        out = []
        for i, t in enumerate(batch):
            gt = data.gt_poses(t.traj, t.curr, list(range(t.curr + 1, t.curr + h + 1)))
            pos, yaw = plan.positions[i].double().cpu().numpy(), plan.yaw[i].double().cpu().numpy()
            out.append({
                "index": t.index, "traj": t.traj, "curr": t.curr, "frames": h,
                "metrics": _metrics(pos, yaw, gt),
                "decision_cost": _rounded(plan.decision_cost[i].cpu()),
                "final_cost": _rounded(plan.final_cost[i].cpu()),
                "plan": {"positions": _rounded(pos), "yaw": _rounded(yaw)},
                "gt": {"positions": _rounded(gt[:, :2]), "yaw": _rounded(gt[:, 2])},
            })
        return out

    return solve


def proposals_solver(
    predict: Predictor, cost: PlanningCost, data: PlanningData, proposals: Proposals,
    config: PlanEvalConfig, spec: DatasetSpec, device: torch.device,
) -> Solver:
    """Solver for `run_planning_eval`: rank each sample's proposals by the world-model cost."""
    k = config.context_size

    def solve(batch: list[PlanTask], h: int, gen: torch.Generator) -> list[dict]:
        sel = [t.index for t in batch]  # proposal tasks are indexed by their row in the file
        pos, yaw = proposals.positions[sel], proposals.yaw[sel]
        actions = torch.as_tensor(proposal_actions(pos, yaw, spec), dtype=torch.float32, device=device)
        x_cond = torch.stack([data.latents(t.traj, list(range(t.curr - k + 1, t.curr + 1))) for t in batch]).to(device)
        goal = torch.cat([data.goals(cost, t.traj, [t.curr + h]) for t in batch]).to(device)
        ranked = rank_proposals(predict, cost, x_cond, goal, actions, config.cem.repeats, gen, config.cem.max_batch)
        out = []
        for i, t in enumerate(batch):
            gt = data.gt_poses(t.traj, t.curr, list(range(t.curr + 1, t.curr + h + 1)))
            per = [_metrics(pos[i, j], yaw[i, j], gt) for j in range(pos.shape[1])]
            chosen = int(ranked.chosen[i])
            out.append({
                "index": t.index, "traj": t.traj, "curr": t.curr, "frames": h,
                "chosen": chosen, "cost": _rounded(ranked.cost[i].cpu()),
                "metrics": per[chosen], "metrics_first": per[0],
                "metrics_oracle": min(per, key=lambda m: m["ate"]),
                "gt": {"positions": _rounded(gt[:, :2]), "yaw": _rounded(gt[:, 2])},
            })
        return out

    return solve

# ============================================================================ the whole evaluation
SCHEMA = "arforcing.eval.plan/1"


def versions() -> dict:
    import platform

    import arforcing

    return {"arforcing": arforcing.__version__, "torch": torch.__version__, "python": platform.python_version()}


def evaluate_plan(
    model: PlanningModel, root: str | Path, dataset: str, out_dir: str | Path, config: PlanEvalConfig, *,
    splits: str | None = None, split: str = "test", index: str | None = None, limit: int | None = None,
    proposals: str | Path | None = None, alexnet_weights: str | None = None, lpips_module=None,
    command: str | None = None, progress: bool = True,
) -> dict:
    """Open-loop planning evaluation; writes and returns `OUT/plan_<dataset>.json` (schema in
    docs/planning.md). Everything that can be wrong with the input fails before the long loop."""
    spec = get_dataset(dataset, root=root)
    param_factory = lambda n: get_parameterization(config.param, n, spec)  # noqa: E731 (validated next)
    param_factory(DECISION_STRIDE)
    prior = config.prior or plan_prior(dataset, spec)
    config = replace(config, prior=prior, context_size=model.context_size, fps=spec.fps)
    paths = DatasetPaths(root, dataset, splits)
    if proposals is not None:
        props = load_proposals(proposals, dataset)
        trajs = split_trajectories(paths, split)
        n = props.positions.shape[2]
        tasks = [PlanTask(i, t, c) for i, (t, c) in enumerate(zip(props.trajs, props.currs))]
        for t in tasks:
            if t.traj not in trajs or t.curr - model.context_size + 1 < 0 or t.curr + n >= trajs[t.traj].n_frames:
                raise DataFormatError(f"{proposals}: sample {t.index} ({t.traj!r}, curr {t.curr}) needs frames "
                                      f"{t.curr - model.context_size + 1}..{t.curr + n} of a trajectory of the "
                                      f"{split!r} split")
        tasks = evenly_spaced(tasks, limit)
        tasks_by_h = {n: tasks}
        info = {"source": str(proposals), "split": split, "n_samples": len(tasks),
                "n_proposals": props.positions.shape[1]}
    else:
        tasks, trajs, info = load_planning_tasks(paths, model.context_size, split=split, index=index, limit=limit)
        frames = [horizon_frames(s, spec.fps) for s in config.horizons_s]
        tasks_by_h = {h: [t for t in tasks if t.curr + h < trajs[t.traj].n_frames] for h in frames}
        for seconds, h in zip(config.horizons_s, frames):
            if not tasks_by_h[h]:  # an empty horizon would be reported with no samples, as if it were scored
                room = max((trajs[t.traj].n_frames - 1 - t.curr for t in tasks), default=0)
                raise ValueError(
                    f"--horizons {seconds:g}: a {seconds:g} s horizon is {h} frames at {spec.fps:g} fps, but no sample "
                    f"of {info['source']} ({len(tasks)} samples) has more than {room} frames after its current "
                    f"frame, so nothing could be scored; choose a horizon of at most {room / spec.fps:g} s")
    check_compatible(model, trajs, dataset)
    cost = build_cost(config.cost, decode=partial(model.tokenizer.decode, size=model.image_size),
                      alexnet_weights=alexnet_weights, device=model.device, lpips_module=lpips_module)
    data = FramePlanningData(trajs, spec, model, config.seed)
    out_dir = Path(out_dir)
    mode = "proposals" if proposals is not None else "cem"
    fingerprint = {"schema": SCHEMA, "mode": mode, "model": stable_identity(model.identity), "config": config.to_dict(),
                   "dataset": dataset, "index": info["source"], "cost": cost.name}
    store = ResumeStore(out_dir / f"plan_{dataset}.work", fingerprint)
    if mode == "cem":
        solve = cem_solver(model.predict, cost, param_factory, data, config, prior, model.device)
        groups = ("metrics",)
    else:
        solve = proposals_solver(model.predict, cost, data, props, config, spec, model.device)
        groups = ("metrics", "metrics_first", "metrics_oracle")
    summary = run_planning_eval(solve, tasks_by_h, config, store, device=model.device, metric_groups=groups,
                                progress=progress)
    for h, entry in zip(tasks_by_h, summary.values()):
        entry["n_excluded"] = len(tasks) - len(tasks_by_h[h])  # samples whose trajectory ends before t+H
        if mode == "proposals":
            entry.pop("decisions")  # proposals are scored whole, not as 8-frame decisions
    out = {
        "schema": SCHEMA, "mode": mode, "dataset": {"name": dataset, **spec.to_dict()}, "model": model.identity,
        "config": config.to_dict(), "cost": {"name": cost.name, "source": cost.source},
        "index": info, "horizons": summary,
        "seeds": {"seed": config.seed, "per_batch_generator": "sha256(seed:frames:first_index) -> torch.Generator",
                  "encode": "sha256(seed:encode:traj:frames)", "bootstrap_seed": config.seed},
        "command": command, "versions": versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "samples": [store.records[f"h{h}/{t.index}"] for h, ts in tasks_by_h.items() for t in ts],
    }
    shard = current_shard()
    if shard.is_main:
        atomic_write_json(out_dir / f"plan_{dataset}.json", out)
    shard.barrier()
    return out


# ============================================================================ loading a checkpoint
def planning_model(checkpoint: str, *, which: str = "ema", device: str = "cpu", sampler: str = "ddim",
                   steps: int | str = 10, update=None, tokenizer: str | None = None,
                   tokenizer_path: str | None = None, image_size: int | None = None,
                   clip_denoised: bool = False, compile: bool = False, bf16: bool = False) -> PlanningModel:
    """Load a checkpoint (`evaluation.world_model.load_world_model`) as a `PlanningModel`.
    clip_denoised: clip x̂0 to [-1, 1] while sampling, where the latents live there (off = NWM's
    behaviour; `world_model.clip_applies`); compile: torch.compile
    the model (`rollout.compile_for_sampling`); bf16: CUDA bf16 autocast (`cem.rollout_predictor`);
    update: how generated frames enter the context (`arforcing.context.ContextUpdate`)."""
    from arforcing.context import ContextUpdate
    from arforcing.evaluation.world_model import CheckpointPredictor, clip_applies, load_world_model
    from arforcing.planning.cem import rollout_predictor
    from arforcing.rollout import compile_for_sampling

    update = update or ContextUpdate()

    wm = load_world_model(checkpoint, which=which, device=device, tokenizer=tokenizer,
                          tokenizer_path=tokenizer_path, image_size=image_size)
    if compile:
        wm.model = compile_for_sampling(wm.model)
    m = wm.config.model
    identity = CheckpointPredictor(wm, sampler=sampler, steps=steps, update=update,
                                   checkpoint=checkpoint, device=device, clip_denoised=clip_denoised).identity()
    predict = rollout_predictor(wm.model, wm.diffusion, sampler=sampler, steps=steps, update=update,
                                tokenizer=wm.tokenizer, clip_denoised=clip_applies(wm.tokenizer, clip_denoised),
                                bf16=bf16)
    latent = (m.in_channels, m.input_size, m.input_size)
    return PlanningModel(predict, wm.tokenizer, wm.image_size, wm.context_size, latent, torch.device(device), identity)
