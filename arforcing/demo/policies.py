"""The navigation-policy rows of the demo's planning table (the paper's 2 s table).

GNM and NoMaD (CPU sizes, `arforcing.policies`) are trained once on the world's training
environments, then scored on the same planning index as CEM planning: each policy alone, and
NoMaD's proposals ranked by a world model ("NWM + NoMaD xN": the seed-0 continued-parallel arm,
whose rollout of each proposal ends closest to the goal under the planning cost). In closed loop
each policy drives the simulator itself, on the episodes and goal distances of the arms' closed loop.
Both stages are resumable like every other (policy runs resume from their checkpoints; the
planning evaluations from their shards).

`train_world_policies` and `evaluate_world_policies` are the same two steps for any embedded world
(docs/policies.md, "Library calls"). The table's rows from the planners
(`evaluation.policy_planning.PolicyPlanner`, `planning.proposals.RankedProposals`): `policy_alone`
scores the policy on CEM planning's samples (NWM's 4-frame context) at 2 s; `policy_proposals`
ranks max(N) NoMaD samples once and writes one planning JSON per N from the first N of them
(`first_n`), so every xN shares one set of rollouts (`eval plan --policy / --propose` too).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from arforcing.demo.profiles import DemoProfile

if TYPE_CHECKING:
    from arforcing.evaluation.policy_planning import PolicyPlanner
    from arforcing.planning.costs import PlanningCost
    from arforcing.planning.planner import PlanningModel
    from arforcing.policies.train import PolicyTrainResult
    from arforcing.policies.train_config import PolicyTrainConfig

WORLD_CONTEXT = 4  # the world model's context frames (NWM's), which decide the planning index's valid samples
POLICY_HORIZON = 8  # steps of the policy rows: 2 s at 4 fps


def train_policies(p: DemoProfile, root: Path, out: Path, train_envs: list[str], *, progress: bool) -> tuple[dict, list]:
    """OUT/gnm and OUT/nomad, each a `policy train` run of `eval.policy_steps` steps."""
    steps = p.eval.policy_steps
    results = train_world_policies(root, out, datasets=list(train_envs), steps={"gnm": steps, "nomad": steps},
                                   seed=0, device="cpu", progress=progress, threads=p.train.num_threads)
    return {kind: {"steps": steps, "dir": kind} for kind in results}, [out / kind for kind in results]


def evaluate_policies(p: DemoProfile, root: Path, policies_dir: Path, world_model_run: Path, out: Path,
                      datasets: list[str], cost: str, *, progress: bool) -> tuple[dict, list]:
    """Planning JSONs of the policy rows for every environment: {dataset: {row: file relative to OUT}}."""
    from arforcing.evaluation.planning import planning_model

    e = p.eval
    steps = int(e.plan_steps) if str(e.plan_steps).isdigit() else e.plan_steps
    world_model = planning_model(str(world_model_run), sampler=e.sampler, steps=steps, clip_denoised=e.clip_denoised)
    rows = evaluate_world_policies({"gnm": policies_dir / "gnm", "nomad": policies_dir / "nomad"}, root, datasets,
                                   out, world_model=world_model, samples=tuple(e.policy_proposals), cost=cost,
                                   repeats=e.plan_repeats, seed=0, limit=e.plan_samples, progress=progress)
    files = {d: {row: str(Path(f).relative_to(out)) for row, f in r.items()} for d, r in rows.items()}
    closed = _closed_loop(p, root, policies_dir, out, datasets, progress=progress)
    written = [Path(f) for r in rows.values() for f in r.values()] + [out / f for r in closed.values()
                                                                       for f in r.values()]
    return {"files": files, "closed_loop_files": closed, "world_model": world_model_run.name}, written


def _closed_loop(p: DemoProfile, root: Path, policies_dir: Path, out: Path, datasets: list[str], *,
                 progress: bool) -> dict[str, dict[str, str]]:
    """{dataset: {GNM / NoMaD: closed-loop JSON relative to OUT}}: each policy driving the simulator."""
    from arforcing.evaluation.closed_loop import ClosedLoopConfig

    e = p.eval
    if e.closed_loop_episodes <= 0 or not e.closed_loop_goals_s:
        return {}
    cfg = ClosedLoopConfig(goals_s=tuple(e.closed_loop_goals_s), episodes=e.closed_loop_episodes,
                           execute=e.closed_loop_execute, budget_factor=e.closed_loop_budget_factor,
                           seed=0)
    rows = evaluate_world_policies_closed_loop({"gnm": policies_dir / "gnm", "nomad": policies_dir / "nomad"}, root,
                                               datasets, out, cfg, progress=progress,
                                               command=f"arforcing demo --profile {p.name}")
    return {d: {row: str(Path(f).relative_to(out)) for row, f in r.items()} for d, r in rows.items()}


def policy_rows(out: Path, files: dict[str, dict[str, str]]) -> dict:
    """{dataset: {row: the planning (or closed-loop) JSON's per-horizon summary}} for summary.json."""
    table: dict = {}
    for dataset, rows in files.items():
        for row, rel in rows.items():
            data = json.loads((out / rel).read_text())
            table.setdefault(dataset, {})[row] = data["horizons"]
    return table


def world_training_envs(root: str | Path) -> list[str]:
    """The training environments of an embedded world (ROOT/world/manifest.json, role "train")."""
    manifest = Path(root) / "world" / "manifest.json"
    if not manifest.is_file():
        raise FileNotFoundError(f"{manifest}: not an embedded world (run `arforcing world generate`)")
    envs = json.loads(manifest.read_text())["envs"]
    names = [name for name, env in envs.items() if env.get("role") == "train"]
    if not names:
        raise ValueError(f"{manifest}: no environment with role 'train'")
    return names


def world_policy_config(kind: str, root: str | Path, datasets: list[str], *, steps: int, batch_size: int = 32,
                        seed: int = 0, device: str = "auto", progress: bool = False, threads: int = 0
                        ) -> PolicyTrainConfig:
    """The CPU-sized GNM or NoMaD run of configs/policies/<kind>_world.yaml on `datasets` under `root`."""
    from arforcing.policies.train_config import policy_train_config_from_dict

    if kind == "gnm":
        loss = {"alpha": 0.5, "min_action": 2, "max_action": 10}
        optim = {"optimizer": "adam", "lr": 7e-4, "betas": [0.9, 0.98]}
    elif kind == "nomad":
        loss = {"alpha": 1e-4, "min_action": 3, "max_action": 20, "goal_mask_prob": 0.5}
        # 10x the published 1e-4: a CPU run has ~1e3 steps, not the published run's ~1e5 (docs/policies.md,
        # "Learning rate")
        optim = {"optimizer": "adamw", "lr": 1e-3, "betas": [0.9, 0.999], "weight_decay": 0.01,
                 "schedule": "cosine", "warmup_steps": min(100, steps // 10)}
    else:
        raise ValueError(f"policy kind {kind!r}: expected gnm or nomad")
    return policy_train_config_from_dict({
        "policy": {"size": f"{kind}-cpu"}, "data": {"root": str(root), "datasets": list(datasets), "split": "train"},
        "loss": loss, "optim": optim, "ema": {"decay": 0.999, "warmup": True},
        "train": {"max_steps": steps, "batch_size": batch_size, "seed": seed, "device": device,
                  "num_threads": threads},
        "checkpoint": {"every": max(1, min(250, steps))}, "log": {"progress": progress}})


def train_world_policies(root: str | Path, out_dir: str | Path, *, datasets: list[str] | None = None,
                         steps: dict[str, int] | None = None, batch_size: int = 32, seed: int = 0,
                         device: str = "auto", progress: bool = False, threads: int = 0
                         ) -> dict[str, PolicyTrainResult]:
    """Train (or resume) a CPU-sized GNM and NoMaD on the world's training environments:
    OUT/gnm and OUT/nomad, each a `policy train` run. `steps` per kind (default 3000 each)."""
    from arforcing.policies.train import train_policy

    datasets = datasets or world_training_envs(root)
    steps = {"gnm": 3000, "nomad": 3000, **(steps or {})}
    return {kind: train_policy(world_policy_config(kind, root, datasets, steps=steps[kind], batch_size=batch_size,
                                                   seed=seed, device=device, progress=progress, threads=threads),
                               Path(out_dir) / kind)
            for kind in ("gnm", "nomad")}


POLICY_LABELS = {"gnm": "GNM", "nomad": "NoMaD"}  # the rows of the paper's planning table


def _check_horizon(planner: PolicyPlanner) -> None:
    if planner.config.len_traj_pred < POLICY_HORIZON:
        raise ValueError(f"{planner.directory}: the policy predicts {planner.config.len_traj_pred} steps, the 2 s "
                         f"horizon needs {POLICY_HORIZON} (the published GNM predicts 5: train one with "
                         f"len_traj_pred = {POLICY_HORIZON})")


def policy_alone(planner: PolicyPlanner, root: str | Path, dataset: str, out_dir: str | Path, **kw) -> dict[str, dict]:
    """The policy alone on CEM planning's samples at 2 s: {"plan_<dataset>_policy.json": planning JSON}.
    `kw`: `evaluate_plan`'s seed / batch_size (as `seed`, `batch_size`) and sample options."""
    from arforcing.evaluation.planning import PlanEvalConfig, evaluate_plan
    from arforcing.data.registry import get_dataset

    _check_horizon(planner)
    fps = get_dataset(dataset, root=root).fps
    cfg = PlanEvalConfig(horizons_s=(POLICY_HORIZON / fps,), seed=kw.pop("seed", 0), batch_size=kw.pop("batch_size", 1))
    name = f"plan_{dataset}_policy"
    return {f"{name}.json": evaluate_plan(planner, root, dataset, out_dir, cfg, index_context=WORLD_CONTEXT, name=name,
                                          **kw)}


def policy_proposals(planner: PolicyPlanner, world_model: PlanningModel, cost: PlanningCost, samples: tuple[int, ...],
                     root: str | Path, dataset: str, out_dir: str | Path, *, repeats: int = 3,
                     max_batch: int | None = None, **kw) -> dict[str, dict]:
    """NoMaD's samples ranked by `world_model` at 2 s, one JSON per N of `samples`:
    {"plan_<dataset>_x<N>.json": planning JSON}, all from one ranking of max(N) samples."""
    from arforcing.data.registry import get_dataset
    from arforcing.evaluation.planning import PlanEvalConfig, evaluate_plan
    from arforcing.planning.proposals import RankedProposals
    from arforcing.utils.io import atomic_write_json

    if not samples or min(samples) < 1:
        raise ValueError(f"--samples must be positive, got {samples}")
    _check_horizon(planner)
    spec = get_dataset(dataset, root=root)
    ranker = RankedProposals(planner, world_model, cost, max(samples), repeats=repeats, max_batch=max_batch, spec=spec)
    cfg = PlanEvalConfig(horizons_s=(POLICY_HORIZON / spec.fps,), seed=kw.pop("seed", 0),
                         batch_size=kw.pop("batch_size", 1))
    doc = evaluate_plan(ranker, root, dataset, out_dir, cfg, name=f"plan_{dataset}_proposals", **kw)
    out = {f"plan_{dataset}_x{n}.json": first_n(doc, n, planner.identity) for n in samples}
    for file, view in out.items():
        atomic_write_json(Path(out_dir) / file, view)
    return out


def first_n(doc: dict, n: int, policy: dict) -> dict:
    """The "xN" row of a ranking's planning JSON: each sample's lowest-cost candidate among its first
    n (`metrics`), the first one, i.e. the policy's own draw (`metrics_policy`), and the best ATE
    of the n (`metrics_oracle`: what a perfect ranker would get)."""
    from arforcing.evaluation.planning import summarize

    samples = []
    for r in doc["samples"]:
        per = r["proposals"]["metrics"][:n]
        chosen = next(j for j in r["ranking"] if j < n)
        first = {"positions": r["proposals"]["positions"][0], "yaw": r["proposals"]["yaw"][0]}
        samples.append({"index": r["index"], "traj": r["traj"], "curr": r["curr"], "frames": r["frames"],
                        "plan": first, "gt": r["gt"], "cost": r["cost"][:n], "chosen": chosen, "metrics": per[chosen],
                        "proposals": {k: r["proposals"][k][:n] for k in ("positions", "yaw")},
                        "metrics_policy": per[0], "metrics_oracle": min(per, key=lambda m: m["ate"])})
    seed = doc["config"]["seed"]
    horizons = {}
    for seconds, entry in doc["horizons"].items():
        recs = [s for s in samples if s["frames"] == entry["frames"]]
        horizons[seconds] = {"frames": entry["frames"], "n": entry["n"], "n_excluded": entry["n_excluded"],
                             **{g: summarize({m: [s[g][m] for s in recs] for m in recs[0][g]}, seed) if recs else {}
                                for g in ("metrics", "metrics_policy", "metrics_oracle")}}
    return {**doc, "mode": "policy_proposals", "n_proposals": n, "policy": policy, "horizons": horizons,
            "samples": samples}


def evaluate_world_policies_closed_loop(policies: dict[str, str | Path], root: str | Path, datasets: list[str],
                                        out_dir: str | Path, cfg, *, device: str = "cpu", progress: bool = False,
                                        command: str = "arforcing") -> dict[str, dict[str, Path]]:
    """Closed-loop JSONs of each policy driving the simulator, for each dataset: {dataset: {"GNM": path, ...}}.
    Output under OUT/<dataset>/<kind>_closed_loop/ (resumable like every closed-loop run)."""
    from arforcing.evaluation.closed_loop import evaluate_closed_loop
    from arforcing.evaluation.policy_planning import PolicyPlanner

    out: dict[str, dict[str, Path]] = {}
    for kind, path in policies.items():
        planner = PolicyPlanner(path, device=device)
        for dataset in datasets:
            where = Path(out_dir) / dataset / f"{kind}_closed_loop"
            evaluate_closed_loop(planner, root, dataset, where, cfg, progress=progress,
                                 command=f"{command} (closed loop {POLICY_LABELS[kind]} {dataset})")
            out.setdefault(dataset, {})[POLICY_LABELS[kind]] = where / f"closed_loop_{dataset}.json"
    return out


def evaluate_world_policies(
    policies: dict[str, str | Path], root: str | Path, datasets: list[str], out_dir: str | Path, *,
    world_model: PlanningModel | None = None, samples: tuple[int, ...] = (16, 32), cost: str = "latent",
    repeats: int = 3, max_batch: int | None = None, seed: int = 0, limit: int | None = None,
    split: str = "test", device: str = "cpu", alexnet_weights: str | None = None, progress: bool = False,
) -> dict[str, dict[str, Path]]:
    """Planning JSONs of the policy rows of the 2 s table for each dataset:
    {dataset: {"GNM": path, "NoMaD": path, "NWM + NoMaD x16": path, ...}}.

    `policies` maps "gnm" / "nomad" to a run or policy dir (either may be absent); the proposal
    rows need `world_model` (e.g. `evaluation.planning.planning_model(checkpoint, ...)`) and a
    NoMaD. Output under OUT/<dataset>/<row>/ (resumable like every planning run)."""
    from arforcing.evaluation.planning import model_cost
    from arforcing.evaluation.policy_planning import PolicyPlanner

    loaded = {kind: PolicyPlanner(path, device=device) for kind, path in policies.items()}
    common = dict(seed=seed, limit=limit, split=split, progress=progress)
    out: dict[str, dict[str, Path]] = {}
    for dataset in datasets:
        rows: dict[str, Path] = {}
        for kind, planner in loaded.items():
            where = Path(out_dir) / dataset / kind
            (file,) = policy_alone(planner, root, dataset, where, **common)
            rows[POLICY_LABELS[kind]] = where / file
        if world_model is not None and "nomad" in loaded and samples:
            where = Path(out_dir) / dataset / "nomad_proposals"
            planning_cost = model_cost(world_model, cost, alexnet_weights=alexnet_weights)
            policy_proposals(loaded["nomad"], world_model, planning_cost, samples, root, dataset, where,
                             repeats=repeats, max_batch=max_batch, **common)
            for n in samples:
                rows[f"NWM + NoMaD x{n}"] = where / f"plan_{dataset}_x{n}.json"
        out[dataset] = rows
    return out
