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
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import time
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from arforcing.data.actions import relative_poses
from arforcing.data.format import DataFormatError, DatasetPaths, Trajectory, read_eval_index
from arforcing.data.images import load_frames
from arforcing.data.registry import DatasetSpec, get_dataset
from arforcing.data.split import load_split_trajectories
from arforcing.evaluation.stats import bootstrap_means
from arforcing.metrics.trajectory import trajectory_metrics
from arforcing.planning.cem import CEMConfig, Predictor, plan_open_loop, rank_proposals
from arforcing.planning.costs import PlanningCost, build_cost, check_cost_available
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

DECISION_STRIDE = 8  # frames per planning decision (paper appendix: stride 8, goal at +8)
DEFAULT_HORIZONS_S = (2, 4, 8, 16)


def horizon_frames(seconds: float, fps: float, stride: int = DECISION_STRIDE) -> int:
    """Frames of a planning horizon; must be a whole number of decision strides."""
    frames = seconds * fps
    if frames <= 0 or abs(frames - round(frames)) > 1e-9 or round(frames) % stride:
        raise ValueError(
            f"planning horizon {seconds} s at {fps} fps = {frames:g} frames; expected a positive multiple "
            f"of the {stride}-frame decision stride (at 4 fps: 2, 4, 6, 8, ... s)"
        )
    return int(round(frames))


# ============================================================================ the evaluation run
@dataclass(frozen=True)
class PlanTask:
    """One planning sample: the context ends at frame `curr` of `traj`; `index` is its position
    in the planning index (the key for resuming)."""

    index: int
    traj: str
    curr: int


class PlanningData(Protocol):
    """What the evaluation reads (see `FramePlanningData`)."""

    def latents(self, traj: str, indices: list[int]) -> torch.Tensor:
        """(N, C, h, w) latents of frames `indices`."""

    def goals(self, cost: PlanningCost, traj: str, indices: list[int]) -> torch.Tensor:
        """(N, ...) goal representations of frames `indices`, prepared for `cost`."""

    def gt_poses(self, traj: str, curr: int, indices: list[int]) -> np.ndarray:
        """(N, 3) poses of frames `indices` in frame `curr`: x, y in spacing units, wrapped dyaw."""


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


def seed_for(seed: int, *parts: object) -> int:
    """A 63-bit seed derived from the run seed and a key (horizon, sample index, ...): a sample's
    randomness does not depend on which other samples ran before it (resume-safe)."""
    digest = hashlib.sha256(":".join(str(p) for p in (seed, *parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


class ResumeStore:
    """Finished records of a run: a work directory with `run.json` (the run's fingerprint) and one
    shard per finished batch, each written atomically, so resuming costs O(batch) I/O per batch
    and a kill at any instant loses at most the batch in flight. A directory whose fingerprint
    differs from the current run is refused (the message names the differing fields)."""

    def __init__(self, work_dir: Path, fingerprint: dict) -> None:
        self.dir = Path(work_dir)
        self.fingerprint = json.loads(json.dumps(fingerprint))  # normalise tuples etc.
        self.records: dict[str, dict] = {}
        run = self.dir / "run.json"
        if run.is_file():
            try:
                old = json.loads(run.read_text())
                shards = [json.loads(f.read_text()) for f in sorted(self.dir.glob("shard_*.json"))]
            except json.JSONDecodeError as err:
                raise ValueError(f"{self.dir}: unreadable partial results ({err}); delete it to start over") from err
            if old != self.fingerprint:
                diff = sorted(k for k in set(old) | set(self.fingerprint) if old.get(k) != self.fingerprint.get(k))
                raise ValueError(
                    f"{self.dir}: partial results of a different run (differs in: {', '.join(diff)}); "
                    "use another --out directory or delete it to start over"
                )
            for shard in shards:
                self.records.update(shard)
        else:
            atomic_write_json(run, self.fingerprint)

    def __contains__(self, key: str) -> bool:
        return key in self.records

    def add(self, records: dict[str, dict]) -> None:
        name = hashlib.sha256("|".join(sorted(records)).encode()).hexdigest()[:16]
        atomic_write_json(self.dir / f"shard_{name}.json", records, indent=None)
        self.records.update(records)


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
    """
    total = sum(len(t) for t in tasks_by_horizon.values())
    done = sum(f"h{h}/{t.index}" in store for h, ts in tasks_by_horizon.items() for t in ts)
    bar = tqdm(total=total, initial=done, desc="plan", unit="sample", disable=not progress, dynamic_ncols=True)
    try:
        for h, tasks in tasks_by_horizon.items():
            for start in range(0, len(tasks), config.batch_size):
                batch = tasks[start : start + config.batch_size]
                keys = [f"h{h}/{t.index}" for t in batch]
                if all(k in store for k in keys):
                    continue
                gen = torch.Generator(device=device).manual_seed(seed_for(config.seed, h, batch[0].index))
                store.add(dict(zip(keys, solve(batch, h, gen))))
                bar.update(len(batch))
    finally:
        bar.close()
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


# ============================================================================ data and model
@dataclass
class PlanningModel:
    """A world model as planning sees it: latent-level `predict`, its tokenizer and geometry.
    `identity` (checkpoint path, weights hash, sampler, ...) goes into the output JSON."""

    predict: Predictor
    tokenizer: object
    image_size: int
    context_size: int
    latent_shape: tuple[int, int, int]
    device: torch.device
    identity: dict


class FramePlanningData:
    """`PlanningData` over trajectories on disk: JPEG frames through the image pipeline, encoded
    with the model's tokenizer (posterior draws seeded by the frames' identity, so reproducible)."""

    def __init__(self, trajs: dict[str, Trajectory], spec: DatasetSpec, model: PlanningModel, seed: int = 0):
        self.trajs, self.spec, self.model, self.seed = trajs, spec, model, seed

    def _images(self, traj: str, indices: list[int]) -> torch.Tensor:
        t = self.trajs[traj]
        return load_frames([t.frame_path(i) for i in indices], self.model.image_size)

    def latents(self, traj: str, indices: list[int]) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed_for(self.seed, "encode", traj, *indices))
        return self.model.tokenizer.encode(self._images(traj, indices).to(self.model.device), generator=gen)

    def goals(self, cost: PlanningCost, traj: str, indices: list[int]) -> torch.Tensor:
        if cost.uses_images:
            return cost.goal_from_image(self._images(traj, indices).to(self.model.device))
        return cost.goal_from_latent(self.latents(traj, indices))

    def gt_poses(self, traj: str, curr: int, indices: list[int]) -> np.ndarray:
        t = self.trajs[traj]
        return relative_poses(t.position, t.yaw, curr, indices, self.spec)


def evenly_spaced(items: list, limit: int | None) -> list:
    """`limit` items spread evenly over `items` (all of them when limit is None or large)."""
    if limit is not None and limit < 1:
        raise ValueError(f"--limit must be >= 1, got {limit}")
    if limit is None or limit >= len(items):
        return items
    keep = np.unique(np.linspace(0, len(items) - 1, limit).round().astype(np.int64))
    return [items[k] for k in keep]


def split_trajectories(paths: DatasetPaths, split: str) -> dict[str, Trajectory]:
    """The validated trajectories of `split`; an empty split is an error."""
    trajs = {t.name: t for t in load_split_trajectories(paths, split)}
    if not trajs:
        raise ValueError(f"{paths.split_file(split)}: the {split!r} split of dataset {paths.dataset!r} is empty; "
                         "nothing to plan")
    return trajs


def load_planning_tasks(
    paths: DatasetPaths, context_size: int, *, split: str = "test", index: str | None = None,
    index_stride: int = 16, limit: int | None = None,
) -> tuple[list[PlanTask], dict[str, Trajectory], dict]:
    """Planning samples of `split`: its `navigation_eval.pkl` (or `index` = a path / "generate").

    Every entry is checked before any work: its trajectory is in the split, the K context frames
    and the goal range (curr + max_goal) lie inside the trajectory, and the first decision's goal
    (curr + 8) exists. `limit` keeps an evenly spaced subset. Returns tasks, trajectories, index info.
    """
    split_file = paths.split_file(split)
    trajs = split_trajectories(paths, split)
    default = paths.eval_index(split, "navigation_eval")
    index = index or (str(default) if default.is_file() else "generate")
    if index == "generate":
        entries = [(n, c, DECISION_STRIDE, DECISION_STRIDE) for n, t in trajs.items()
                   for c in range(context_size - 1, t.n_frames - DECISION_STRIDE, index_stride)]
        source = f"generated (stride {index_stride}, goal +{DECISION_STRIDE})"
    else:
        entries, source = read_eval_index(index), index
    if not entries:
        raise ValueError(f"planning index {source} of split {split!r} has no entries")
    tasks = []
    for i, (name, curr, _, max_goal) in enumerate(entries):
        if name not in trajs:
            raise DataFormatError(f"planning index {source}: entry {i} names trajectory {name!r}, not in {split_file}")
        n = trajs[name].n_frames
        last = curr + max(max_goal, DECISION_STRIDE)
        if curr - context_size + 1 < 0 or last >= n:
            raise DataFormatError(
                f"planning index {source}: entry {i} ({name!r}, curr_time {curr}, max_goal {max_goal}) needs frames "
                f"{curr - context_size + 1}..{last} (context {context_size}, goal >= +{DECISION_STRIDE}) but the "
                f"trajectory has frames 0..{n - 1}"
            )
        tasks.append(PlanTask(i, name, curr))
    n_index = len(tasks)
    tasks = evenly_spaced(tasks, limit)
    return tasks, trajs, {"source": source, "split": split, "n_index_entries": n_index, "n_samples": len(tasks)}


def check_compatible(model: PlanningModel, trajs: dict[str, Trajectory], dataset: str) -> None:
    """Refuse a checkpoint whose input the dataset cannot feed (before any long work)."""
    first = next(iter(trajs.values()))
    with Image.open(first.frame_path(0)) as img:
        width, height = img.size
    if width < model.image_size and height < model.image_size:
        raise ValueError(f"dataset {dataset!r} frames are {width}x{height}, smaller than the checkpoint's "
                         f"{model.image_size}x{model.image_size} input: planning would upsample every frame")
    got = tuple(model.tokenizer.latent_shape(model.image_size))
    if got != tuple(model.latent_shape):
        raise ValueError(f"tokenizer latents {got} at {model.image_size} px do not match the checkpoint's "
                         f"input {tuple(model.latent_shape)}")


# ============================================================================ the command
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
    atomic_write_json(out_dir / f"plan_{dataset}.json", out)
    return out


# ============================================================================ CLI
def planning_model(checkpoint: str, *, which: str = "ema", device: str = "cpu", sampler: str = "ddim",
                   steps: int | str = 10, context_update: str = "latent", tokenizer: str | None = None,
                   tokenizer_path: str | None = None, image_size: int | None = None) -> PlanningModel:
    """Load a checkpoint (`evaluation.world_model.load_world_model`) as a `PlanningModel`."""
    from arforcing.evaluation.world_model import CheckpointPredictor, load_world_model
    from arforcing.planning.cem import rollout_predictor

    wm = load_world_model(checkpoint, which=which, device=device, tokenizer=tokenizer,
                          tokenizer_path=tokenizer_path, image_size=image_size)
    m = wm.config.model
    identity = CheckpointPredictor(wm, sampler=sampler, steps=steps, context_update=context_update,
                                   checkpoint=checkpoint, device=device).identity()
    predict = rollout_predictor(wm.model, wm.diffusion, sampler=sampler, steps=steps,
                                context_update=context_update, tokenizer=wm.tokenizer)
    latent = (m.in_channels, m.input_size, m.input_size)
    return PlanningModel(predict, wm.tokenizer, wm.image_size, wm.context_size, latent, torch.device(device), identity)


def parse_floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        values = ()
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    return values


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="training run / checkpoint dir or a model dir (config.json)")
    p.add_argument("--data", required=True, help="dataset root (GNM/NWM format)")
    p.add_argument("--dataset", required=True, help="dataset name under ROOT")
    p.add_argument("--out", required=True, help="output directory (JSON; partial results for resuming)")
    p.add_argument("--cost", choices=("lpips", "latent"), default="lpips",
                   help="terminal cost: LPIPS to the goal image (paper; needs AlexNet weights) or latent MSE")
    p.add_argument("--alexnet-weights", default=None, help="torchvision alexnet-owt-7be5be79.pth for LPIPS")
    p.add_argument("--param", choices=("nwm", "per_step"), default="nwm", help="action parameterisation searched")
    p.add_argument("--candidates", type=int, default=120)
    p.add_argument("--elites", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3, help="rollouts per candidate, costs averaged")
    p.add_argument("--iters", type=int, default=1, help="CEM iterations (NWM's planning command: 1)")
    p.add_argument("--max-batch", type=int, default=None, help="split the candidate batch into chunks of N rows")
    p.add_argument("--prior-mean", type=parse_floats, default=None, help="x,y,yaw initial mean (NWM sample space)")
    p.add_argument("--prior-std", type=parse_floats, default=None, help="x,y,yaw initial std")
    p.add_argument("--sampler", choices=("ddim", "ddpm"), default="ddim")
    p.add_argument("--steps", default="10", help="denoising steps per frame (NWM: ddpm 250)")
    p.add_argument("--context-update", choices=("latent", "pixel_roundtrip"), default="latent")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="test")
    p.add_argument("--splits", default=None, help="splits folder (NWM checkout layout); default ROOT/data_splits")
    p.add_argument("--which", choices=("ema", "model"), default="ema")
    p.add_argument("--device", default="cpu")
    p.add_argument("--tokenizer", default=None, help="model dirs without a training config only")
    p.add_argument("--tokenizer-path", default=None, help="model dirs without a training config only")
    p.add_argument("--image-size", type=int, default=None, help="model dirs without a training config only")
    p.add_argument("--no-progress", action="store_true")


def register_plan(eval_subparsers) -> None:
    """Add `eval plan` and `eval closed-loop` (called by arforcing.commands.eval)."""
    p = eval_subparsers.add_parser(
        "plan", help="open-loop planning: CEM with the world model, ATE/RPE/PosErr/YawErr per horizon",
        description="Plan on the split's navigation_eval.pkl (or a generated index) for horizons of 2-16 s; "
                    "longer horizons chain 8-frame decisions in imagination. Resumable: rerun to continue.")
    add_common_args(p)
    p.add_argument("--horizons", type=parse_floats, default=DEFAULT_HORIZONS_S,
                   help="seconds, multiples of 2 (at 4 fps)")
    p.add_argument("--index", default=None, help="planning index pickle or 'generate' (default: navigation_eval.pkl)")
    p.add_argument("--limit", type=int, default=None, help="evenly spaced subset of N samples")
    p.add_argument("--batch-size", type=int, default=1, help="samples planned together (paper: 1)")
    p.add_argument("--proposals", default=None,
                   help="score candidate trajectories from FILE (.json/.npz) instead of CEM")
    p.set_defaults(func=run_plan_command)
    from arforcing.evaluation.closed_loop import add_closed_loop_parser

    add_closed_loop_parser(eval_subparsers)


def setup_from_args(args: argparse.Namespace) -> tuple[CEMConfig, PlanPrior | None, PlanningModel]:
    """Cheap checks first (nothing loaded yet), then the checkpoint."""
    cem = CEMConfig(args.candidates, args.elites, args.repeats, args.iters, args.max_batch)
    check_cost_available(args.cost, args.alexnet_weights)
    prior = None
    if args.prior_mean is not None or args.prior_std is not None:
        base = plan_prior(args.dataset)
        prior = PlanPrior(tuple(args.prior_mean or base.mean), tuple(args.prior_std or base.std), source="command line")
    steps = int(args.steps) if str(args.steps).isdigit() else args.steps
    model = planning_model(args.checkpoint, which=args.which, device=args.device, sampler=args.sampler, steps=steps,
                           context_update=args.context_update, tokenizer=args.tokenizer,
                           tokenizer_path=args.tokenizer_path, image_size=args.image_size)
    return cem, prior, model


def command_line(args: argparse.Namespace, name: str) -> str:
    """The full command with every option spelled out, to reproduce a run."""
    parts = ["arforcing", "eval", name]
    for key, value in vars(args).items():
        if key in {"func", "command", "eval_command", "no_progress"} or value is None or value is False:
            continue
        parts.append("--" + key.replace("_", "-"))
        if value is not True:
            parts.append(",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else str(value))
    return " ".join(shlex.quote(p) for p in parts)


def run_plan_command(args: argparse.Namespace) -> int:
    cfg = PlanEvalConfig(args.horizons, args.param, args.cost, None, None, args.seed, args.batch_size)
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    for s in args.horizons:
        horizon_frames(s, get_dataset(args.dataset, root=args.data).fps)
    cem, prior, model = setup_from_args(args)
    result = evaluate_plan(model, args.data, args.dataset, args.out, replace(cfg, cem=cem, prior=prior),
                           splits=args.splits, split=args.split, index=args.index, limit=args.limit,
                           proposals=args.proposals, alexnet_weights=args.alexnet_weights,
                           command=command_line(args, "plan"), progress=not args.no_progress)
    for h, entry in result["horizons"].items():
        cells = " ".join(f"{k}={v['mean']:.4g}" for k, v in entry["metrics"].items() if v)
        print(f"{args.dataset} plan {h}s ({entry['n']} samples): {cells}")
    print(f"wrote {Path(args.out) / f'plan_{args.dataset}.json'}")
    return 0
