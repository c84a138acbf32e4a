"""Open-loop planning evaluation (paper: Trajectory Planning, Tables 4-5) -- `arforcing eval plan`.

For every sample of the dataset's planning index (`navigation_eval.pkl`: context ends at frame t,
4 context frames) and every horizon H = 4*s frames (s = 2, 4, 8, 16 seconds at 4 fps), a planner
(`arforcing.planning.planner.Planner`: CEM with the world model in the loop, a policy, proposals
ranked by a world model, or any other) plans H steps from the true frames up to t towards the
goal frames, and the planned poses are compared with the ground truth poses of frames t+1..t+H
(ATE, RPE, PosErr, YawErr; `arforcing.metrics.trajectory`).

The goals of a horizon are the frames 8 apart (t+8, t+16, ..., t+H): the paper's "goal at +8, one
decision per 8-frame stride". CEM chains its decisions: decision j starts from the context the
previous one left *in imagination* -- the world model's rollout of the chosen actions -- so a 16 s
plan is 8 decisions with no real observation after t, exactly the regime where rollout drift matters.

A planner that chose among candidates (`Plan.candidates`, e.g. NoMaD samples ranked by the world
model, the paper's "NWM + NoMaD xN", or a proposals file: `proposal_samples`) is also scored on its
first candidate (`metrics_first`) and on the best one (`metrics_oracle`, lowest ATE).

Runs are resumable: every finished batch of samples is written atomically as a shard under
`OUT/<name>.work/`, next to a fingerprint of the run's configuration (`run.json`); a rerun with the
same configuration skips what is there, a different configuration is refused.

The samples and frames are in `planning_data`; the command line (`eval plan`, `eval closed-loop`)
is `arforcing.commands._eval_plan`, which imports this module only when a command runs.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from arforcing.data.actions import relative_poses
from arforcing.data.format import DataFormatError, DatasetPaths, Trajectory
from arforcing.data.registry import get_dataset
from arforcing.evaluation.planning_data import (
    DECISION_STRIDE,
    PlanTask,
    SampleObservation,
    evenly_spaced,
    goal_indices,
    horizon_frames,
    load_planning_tasks,
    seed_for,
    split_trajectories,
)
from arforcing.evaluation.sharding import current_shard
from arforcing.evaluation.stats import bootstrap_means
from arforcing.metrics.trajectory import trajectory_metrics
from arforcing.planning.cem import CEMConfig, CEMPlanner
from arforcing.planning.costs import build_cost
from arforcing.planning.parameterization import PlanPrior, Proposals, get_parameterization, plan_prior
from arforcing.planning.planner import Plan, Planner, PlanningInput, PlanningModel, rounded
from arforcing.utils.io import atomic_write_json
from arforcing.utils.resume import ResumeStore

DEFAULT_HORIZONS_S = (2, 4, 8, 16)


# ============================================================================ the evaluation run
@dataclass(frozen=True)
class PlanEvalConfig:
    """What the evaluation fixes (goes into the JSON's config, with the planner's `settings()`)."""

    horizons_s: tuple[float, ...] = DEFAULT_HORIZONS_S
    seed: int = 0
    batch_size: int = 1
    context_size: int = 4
    fps: float = 4.0

    def to_dict(self, settings: dict) -> dict:
        """The config as recorded: horizons, then how the planner plans, then the rest."""
        out = asdict(self)
        return {"horizons_s": list(self.horizons_s), **settings, **{k: v for k, v in out.items() if k != "horizons_s"}}


@dataclass
class PlanSamples:
    """The samples of a run: tasks per horizon (frames), the trajectories, and the index info (JSON)."""

    by_horizon: dict[int, list[PlanTask]]
    trajs: dict[str, Trajectory]
    info: dict
    n_tasks: int  # before samples whose trajectory ends too early were excluded per horizon


def index_samples(paths: DatasetPaths, context_size: int, horizons_s: tuple[float, ...], fps: float, *,
                  split: str = "test", index: str | None = None, limit: int | None = None) -> PlanSamples:
    """The planning index's samples (`load_planning_tasks`) per horizon; a horizon no sample reaches
    is an error (it would be reported with no samples, as if it were scored)."""
    tasks, trajs, info = load_planning_tasks(paths, context_size, split=split, index=index, limit=limit)
    frames = [horizon_frames(s, fps) for s in horizons_s]
    by_h = {h: [t for t in tasks if t.curr + h < trajs[t.traj].n_frames] for h in frames}
    for seconds, h in zip(horizons_s, frames):
        if not by_h[h]:
            room = max((trajs[t.traj].n_frames - 1 - t.curr for t in tasks), default=0)
            raise ValueError(
                f"--horizons {seconds:g}: a {seconds:g} s horizon is {h} frames at {fps:g} fps, but no sample "
                f"of {info['source']} ({len(tasks)} samples) has more than {room} frames after its current "
                f"frame, so nothing could be scored; choose a horizon of at most {room / fps:g} s")
    return PlanSamples(by_h, trajs, info, len(tasks))


def proposal_samples(paths: DatasetPaths, proposals: Proposals, source: str, context_size: int, *,
                     split: str = "test", limit: int | None = None) -> PlanSamples:
    """The samples of a proposals file (`load_proposals`): one per row, its horizon the proposals'
    length; a row needing frames outside its trajectory is an error."""
    trajs = split_trajectories(paths, split)
    n = proposals.positions.shape[2]
    tasks = [PlanTask(i, t, c) for i, (t, c) in enumerate(zip(proposals.trajs, proposals.currs))]
    for t in tasks:
        if t.traj not in trajs or t.curr - context_size + 1 < 0 or t.curr + n >= trajs[t.traj].n_frames:
            raise DataFormatError(f"{source}: sample {t.index} ({t.traj!r}, curr {t.curr}) needs frames "
                                  f"{t.curr - context_size + 1}..{t.curr + n} of a trajectory of the {split!r} split")
    tasks = evenly_spaced(tasks, limit)
    info = {"source": str(source), "split": split, "n_samples": len(tasks), "n_proposals": proposals.positions.shape[1]}
    return PlanSamples({n: tasks}, trajs, info, len(tasks))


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


def plan_record(t: PlanTask, h: int, plan: Plan, gt: np.ndarray) -> dict:
    """A sample's record: the plan's metrics, its extras, its candidates (each scored) and poses."""
    rec = {"index": t.index, "traj": t.traj, "curr": t.curr, "frames": h,
           "metrics": _metrics(plan.positions, plan.yaw, gt), **plan.extras}
    c = plan.candidates
    if c is not None:
        per = [_metrics(c.positions[j], c.yaw[j], gt) for j in range(len(c.cost))]
        rec.update(chosen=c.ranking[0], cost=rounded(c.cost), ranking=c.ranking, metrics_first=per[0],
                   metrics_oracle=min(per, key=lambda m: m["ate"]),
                   proposals={"positions": rounded(c.positions), "yaw": rounded(c.yaw), "metrics": per})
    rec["plan"] = {"positions": rounded(plan.positions), "yaw": rounded(plan.yaw)}
    rec["gt"] = {"positions": rounded(gt[:, :2]), "yaw": rounded(gt[:, 2])}
    return rec


Solver = Callable[[list[PlanTask], int, torch.Generator], list[dict]]


def planner_solver(planner: Planner, samples: PlanSamples, spec, seed: int) -> Solver:
    """Solver for `run_planning_eval`: `planner` on each batch, every plan scored against the log."""

    def solve(batch: list[PlanTask], h: int, gen: torch.Generator) -> list[dict]:
        obs = [SampleObservation(samples.trajs[t.traj], t.curr, goal_indices(t.curr, h), seed=seed, key=t.index)
               for t in batch]
        plans = planner.plan(PlanningInput(obs, h, gen))
        out = []
        for t, plan in zip(batch, plans):
            if len(plan.positions) != h:
                raise ValueError(f"the {planner.mode} planner planned {len(plan.positions)} steps of a "
                                 f"{h}-step horizon")
            tr = samples.trajs[t.traj]
            gt = relative_poses(tr.position, tr.yaw, t.curr, list(range(t.curr + 1, t.curr + h + 1)), spec)
            out.append(plan_record(t, h, plan, gt))
        return out

    return solve


def run_planning_eval(
    solve: Solver,
    tasks_by_horizon: dict[int, list[PlanTask]],
    config: PlanEvalConfig,
    store: ResumeStore,
    *,
    device: torch.device,
    progress: bool = True,
) -> dict[str, dict]:
    """Run `solve(batch, H, generator) -> records` over every not-yet-finished batch; return the
    per-horizon summary {str(seconds): {...}} built from all records (old and new): every metric
    group of the records (`metrics`, and `metrics_first` / `metrics_oracle` where plans had
    candidates), and `decisions` where the records have per-decision costs.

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
        entry: dict = {"frames": h}
        if recs and "decision_cost" in recs[0]:
            entry["decisions"] = len(recs[0]["decision_cost"])
        entry["n"] = len(recs)
        for group in [g for g in ("metrics", "metrics_first", "metrics_oracle") if recs and g in recs[0]]:
            names = recs[0][group].keys()
            entry[group] = summarize({n: [r[group][n] for r in recs] for n in names}, config.seed)
        summary[f"{h / config.fps:g}"] = entry
    return summary


# ============================================================================ the whole evaluation
SCHEMA = "arforcing.eval.plan/1"


def versions() -> dict:
    import platform

    import arforcing

    return {"arforcing": arforcing.__version__, "torch": torch.__version__, "python": platform.python_version()}


def evaluate_plan(
    planner: Planner, root: str | Path, dataset: str, out_dir: str | Path, config: PlanEvalConfig, *,
    splits: str | None = None, split: str = "test", index: str | None = None, limit: int | None = None,
    samples: PlanSamples | None = None, index_context: int | None = None, name: str | None = None,
    command: str | None = None, progress: bool = True,
) -> dict:
    """Open-loop evaluation of `planner`; writes and returns `OUT/<name>.json` (default
    `plan_<dataset>`; schema in docs/planning.md). The samples are the planning index's for
    `config.horizons_s`, valid for `index_context` context frames (default: the planner's K), or
    `samples` (e.g. `proposal_samples`). Everything that can be wrong with the input fails before
    the long loop."""
    spec = get_dataset(dataset, root=root)
    config = PlanEvalConfig(config.horizons_s, config.seed, config.batch_size, planner.context_size, spec.fps)
    paths = DatasetPaths(root, dataset, splits)
    samples = samples or index_samples(paths, index_context or planner.context_size, config.horizons_s, spec.fps,
                                       split=split, index=index, limit=limit)
    with Image.open(next(iter(samples.trajs.values())).frame_path(0)) as img:
        planner.check_frames(*img.size, f"dataset {dataset!r}")
    name = name or f"plan_{dataset}"
    out_dir = Path(out_dir)
    cost = planner.cost
    settings = planner.settings()
    fingerprint = {"schema": SCHEMA, "mode": planner.mode, "model": stable_identity(planner.identity),
                   "config": config.to_dict(settings), "dataset": dataset, "index": samples.info["source"],
                   "cost": cost.name if cost else None}
    store = ResumeStore(out_dir / f"{name}.work", fingerprint)
    summary = run_planning_eval(planner_solver(planner, samples, spec, config.seed), samples.by_horizon, config,
                                store, device=planner.device, progress=progress)
    for h, entry in zip(samples.by_horizon, summary.values()):
        entry["n_excluded"] = samples.n_tasks - len(samples.by_horizon[h])  # trajectories ending before t+H
    out = {
        "schema": SCHEMA, "mode": planner.mode, "dataset": {"name": dataset, **spec.to_dict()},
        "model": planner.identity, "config": config.to_dict(settings),
        "cost": {"name": cost.name, "source": cost.source} if cost else None,
        "index": samples.info, "horizons": summary,
        "seeds": {"seed": config.seed, "per_batch_generator": "sha256(seed:frames:first_index) -> torch.Generator",
                  "encode": "sha256(seed:encode:traj:frames)", "bootstrap_seed": config.seed},
        "command": command, "versions": versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "samples": [store.records[f"h{h}/{t.index}"] for h, ts in samples.by_horizon.items() for t in ts],
    }
    shard = current_shard()
    if shard.is_main:
        atomic_write_json(out_dir / f"{name}.json", out)
    shard.barrier()
    return out


# ============================================================================ building the CEM planner
def cem_planner(model: PlanningModel, dataset: str, *, root: str | Path | None = None, param: str = "nwm",
                cost: str = "lpips", cem: CEMConfig = CEMConfig(), prior: PlanPrior | None = None,
                alexnet_weights: str | None = None, lpips_module=None) -> CEMPlanner:
    """CEM with `model` on `dataset`: decisions of 8 steps of parameterisation `param`, the
    dataset's prior (`plan_prior`) unless `prior`, the terminal cost `cost` (`build_cost`)."""
    spec = get_dataset(dataset, root=root)
    parameterization = get_parameterization(param, DECISION_STRIDE, spec)
    planning_cost = model_cost(model, cost, alexnet_weights=alexnet_weights, lpips_module=lpips_module)
    return CEMPlanner(model, planning_cost, cem, parameterization, prior or plan_prior(dataset, spec))


def model_cost(model: PlanningModel, cost: str, *, alexnet_weights: str | None = None, lpips_module=None):
    """The terminal cost `cost` (`build_cost`) on `model`'s frames (decoded at its image size)."""
    return build_cost(cost, decode=partial(model.tokenizer.decode, size=model.image_size),
                      alexnet_weights=alexnet_weights, device=model.device, lpips_module=lpips_module)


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
