"""summary.json: every arm's numbers with CIs over samples and seeds, and the paired differences.

Inputs are the evaluation JSONs of each (arm, seed) run. The unit of every statistic is one
evaluation sample (an observation, a planning sample, a closed-loop episode); per-sample values
come from the JSONs (`per_sample`, `samples`, `episodes`).

CIs over samples and seeds: a two-level percentile bootstrap. Each replicate draws the seeds with
replacement and, inside every drawn seed, its samples with replacement; the statistic is the
mean over drawn seeds of the per-seed means (each seed weighs the same). With one seed this is the
ordinary bootstrap over samples. Training variation between seeds therefore widens the interval
instead of being hidden in a pooled sample count.

Paired differences (the profile's contrasts, e.g. AR Forcing - its ground-truth-context twin, then
every arm - parallel, and model - baseline) pair each sample with the same sample
of the same seed: all arms of a seed are evaluated on the same observations with the same noise.
`excludes_zero` and the verdict say whether the 95% interval leaves zero out; with fewer than
MIN_N_VERDICT paired samples no verdict is given (the interval is still reported).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from arforcing.demo.action_following import action_following, rollout_modes
from arforcing.evaluation.stats import Interval, difference_entry, hierarchical_bootstrap
from arforcing.metrics import METRICS

SCHEMA = "arforcing.demo.summary/1"
LEVEL = 0.95
MIN_N_VERDICT = 8  # paired samples needed before a difference is called significant
PLAN_HIGHER = {"ate": False, "rpe": False, "pos_err": False, "yaw_err": False}
CLOSED_HIGHER = {"success": True, "spl": True, "final_dist": False, "final_yaw_err": False, "collisions": False}
TRAIN_GROUP = "train_envs"  # all training environments pooled


@dataclass(frozen=True)
class EvalRun:
    arm: str
    seed: int
    path: Path


# ----------------------------------------------------------------------------- statistics
def _seed_spread(groups: Sequence[np.ndarray]) -> list[dict]:
    """Per column: each seed's mean and their standard deviation (None with one seed), shown next to the
    interval so that a reader sees how much of it is training variation between seeds."""
    means = np.stack([np.asarray(g, dtype=np.float64).reshape(len(g), -1).mean(axis=0) for g in groups])
    return [{"seed_means": [round(float(v), 6) for v in means[:, j]],
             "seed_sd": float(means[:, j].std(ddof=1)) if len(means) > 1 else None} for j in range(means.shape[1])]


def _statistic(groups: Sequence[np.ndarray], *, seed: int, n_boot: int) -> list[dict]:
    boot = hierarchical_bootstrap(groups, seed=seed, n_boot=n_boot)
    return [{**r, **spread} for r, spread in zip(boot, _seed_spread(groups))]


def _difference(groups: Sequence[np.ndarray], higher_is_better: bool, *, seed: int, n_boot: int) -> list[dict]:
    rows = []
    for r in _statistic(groups, seed=seed, n_boot=n_boot):
        spread = {"n_seeds": r["n_seeds"], "seed_means": r["seed_means"], "seed_sd": r["seed_sd"]}
        if r["ci_low"] is None or r["n"] < MIN_N_VERDICT:
            # a percentile bootstrap of a handful of values is not a 95% interval (with n = 2 both
            # values negative already "excludes zero"): report the numbers, claim nothing
            rows.append({**r, "excludes_zero": False, "verdict": f"too few samples (n < {MIN_N_VERDICT}) for a verdict"})
            continue
        entry = difference_entry(Interval(r["mean"], r["ci_low"], r["ci_high"], r["n"]), higher_is_better)
        rows.append({**entry, **spread})
    return rows


# ----------------------------------------------------------------------------- loading
def _load_dir(path: Path) -> dict:
    out: dict = {"visual": {}, "plan": {}, "closed_loop": {}}
    for f in sorted(path.glob("*.json")):
        if ".partial" in f.name:
            continue
        data = json.loads(f.read_text())
        schema = str(data.get("schema", ""))
        if schema.startswith("arforcing.eval.visual/"):
            out["visual"][(data["dataset"], data["mode_name"])] = data
        elif schema.startswith("arforcing.eval.plan/"):
            out["plan"][data["dataset"]["name"]] = data
        elif schema.startswith("arforcing.eval.closed_loop/"):
            out["closed_loop"][data["dataset"]["name"]] = data
    return out


def _unit_values(data: dict, stream: str, metric: str, env: str) -> dict[str, np.ndarray]:
    block = data.get("per_sample", {})
    values = block.get(stream, {}).get(metric)
    if values is None:
        return {}
    return {f"{env}|{u}": np.asarray(v, dtype=np.float64) for u, v in zip(block["uids"], values)}


def _records(items: Iterable[dict], key_fields: tuple[str, ...], env: str) -> dict[str, dict]:
    return {f"{env}|" + "|".join(str(r[k]) for k in key_fields): r for r in items}


# ----------------------------------------------------------------------------- assembly
class _Builder:
    def __init__(self, runs: Sequence[EvalRun], env_groups: dict[str, list[str]], *, reference: str, seed: int,
                 n_boot: int, contrasts: Sequence[tuple[str, str]] = ()):
        self.runs, self.groups, self.reference, self.seed, self.n_boot = runs, env_groups, reference, seed, n_boot
        self.loaded = {(r.arm, r.seed): _load_dir(r.path) for r in runs}
        self.arms = list(dict.fromkeys(r.arm for r in runs))
        # the paired differences: the named contrasts first (they lead the verdict), then arm - reference;
        # an arm evaluated under a sampler variant (`A@V`) pairs with the others under V, and with itself
        # under the profile's sampler (the sampler's own effect)
        base = [tuple(c) for c in contrasts] + [(a, reference) for a in self.arms if "@" not in a and a != reference]
        variants = list(dict.fromkeys(a.split("@", 1)[1] for a in self.arms if "@" in a))
        pairs = [(a, b) for a, b in base if a in self.arms and b in self.arms]
        for v in variants:
            pairs += [(f"{a}@{v}", f"{b}@{v}") for a, b in base if f"{a}@{v}" in self.arms and f"{b}@{v}" in self.arms]
            pairs += [(a, a.split("@", 1)[0]) for a in self.arms if a.endswith(f"@{v}") and a.split("@", 1)[0] in self.arms]
        self.pairs = list(dict.fromkeys(pairs))
        self.seeds_of = {a: sorted(r.seed for r in runs if r.arm == a) for a in self.arms}
        self.absent: dict[str, str] = {}

    # per-seed unit dictionaries for an (arm, env group, mode, stream, metric)
    def _visual_units(self, arm: str, group: str, mode: str, stream: str, metric: str) -> dict[int, dict]:
        per_seed = {}
        for s in self.seeds_of[arm]:
            units: dict[str, np.ndarray] = {}
            for env in self.groups[group]:
                data = self.loaded[(arm, s)]["visual"].get((env, mode))
                if data is not None:
                    units.update(_unit_values(data, stream, metric, env))
            if units:
                per_seed[s] = units
        return per_seed

    def _stat(self, per_seed: dict[int, dict]) -> list[dict] | None:
        groups = []
        for units in per_seed.values():
            arr = np.stack(list(units.values()))
            arr = arr[np.isfinite(arr).all(axis=1)]
            if len(arr):
                groups.append(arr)
        return _statistic(groups, seed=self.seed, n_boot=self.n_boot) if groups else None

    def _paired(self, a: dict[int, dict], b: dict[int, dict], higher: bool) -> list[dict] | None:
        groups = []
        for s in sorted(set(a) & set(b)):
            common = [u for u in a[s] if u in b[s]]
            if not common:
                continue
            diff = np.stack([a[s][u] - b[s][u] for u in common])
            diff = diff[np.isfinite(diff).all(axis=1)]
            if len(diff):
                groups.append(diff)
        return _difference(groups, higher, seed=self.seed, n_boot=self.n_boot) if groups else None

    def visual(self) -> tuple[dict, dict, dict, dict]:
        results, baselines, diffs, vs_base = {}, {}, {}, {}
        any_data = next(iter(self.loaded.values()))["visual"]
        modes = sorted({m for (_, m) in any_data})
        metrics_info: dict[str, dict] = {}
        for data in any_data.values():
            metrics_info.update(data.get("metrics", {}))
        for name, info in metrics_info.items():
            if info.get("status") != "ok":
                self.absent[name] = info.get("reason", "not available")
        per_sample_metrics = [m for m in metrics_info if m not in self.absent and METRICS[m].per_sample]
        ref = self.reference
        for group in self.groups:
            for mode in modes:
                horizons = self._horizons(group, mode)
                if horizons is None:
                    continue
                # an arm under a sampler variant may stop at a shorter horizon: pairs use the common ones
                h_of = {arm: self._horizons(group, mode, arm) or [] for arm in self.arms}
                for metric in metrics_info:
                    if metric in self.absent:
                        entry = {"status": "absent", "reason": self.absent[metric]}
                        for arm in (a for a in self.arms if h_of[a]):
                            results.setdefault(arm, {}).setdefault(group, {}).setdefault(mode, {})[metric] = entry
                        continue
                    if metric not in per_sample_metrics:
                        self._set_statistic(results, baselines, group, mode, metric, h_of)
                        continue
                    higher = METRICS[metric].higher_is_better
                    units_of = {arm: self._visual_units(arm, group, mode, "model", metric) for arm in self.arms}
                    for a, b in self.pairs:
                        common = [h for h in h_of[a] if h in h_of[b]]
                        if not (units_of[a] and units_of[b] and common):
                            continue
                        d = self._paired(_columns(units_of[a], [h_of[a].index(h) for h in common]),
                                         _columns(units_of[b], [h_of[b].index(h) for h in common]), higher)
                        if d is not None:
                            diffs.setdefault(f"{a}-{b}", {}).setdefault(group, {}).setdefault(mode, {})[metric] = \
                                _with_h(common, d)
                    for arm in self.arms:
                        units = units_of[arm]
                        stat = self._stat(units)
                        if stat is not None:
                            results.setdefault(arm, {}).setdefault(group, {}).setdefault(mode, {})[metric] = {
                                "status": "ok", "per_horizon": _with_h(h_of[arm], stat)}
                        for base in ("copy_last", "mean_frame"):
                            b_units = self._visual_units(arm, group, mode, base, metric)
                            d = self._paired(units, b_units, higher) if b_units else None
                            if d is not None:
                                vs_base.setdefault(f"{arm}-{base}", {}).setdefault(group, {}).setdefault(mode, {})[
                                    metric] = _with_h(h_of[arm], d)
                    first = self.arms[0] if ref not in self.arms else ref
                    for base in ("copy_last", "mean_frame"):
                        units = self._visual_units(first, group, mode, base, metric)
                        # baselines do not depend on the seed: one seed's samples carry them
                        units = dict(list(units.items())[:1])
                        stat = self._stat(units)
                        if stat is not None:
                            baselines.setdefault(base, {}).setdefault(group, {}).setdefault(mode, {})[metric] = {
                                "status": "ok", "per_horizon": _with_h(h_of[first], stat)}
        return results, baselines, diffs, vs_base

    def distances(self) -> dict:
        """Per group, rollout mode, arm and horizon: the world-metric features pooled over environments and
        seeds, and the kernel distance of each arm (and of copy-last) beside its real-vs-real floor at the
        same sample size (`metrics.feature_distance.kid_against_floor`)."""
        from arforcing.metrics.feature_distance import kid_against_floor

        out: dict = {}
        for group, envs in self.groups.items():
            for mode in rollout_modes(self.loaded, envs):
                for arm in self.arms:
                    horizons = self._horizons(group, mode, arm) or []
                    real, fake, ctx = [], [], []
                    for s in self.seeds_of[arm]:
                        for env in envs:
                            feats = ((self.loaded[(arm, s)]["visual"].get((env, mode)) or {}).get("features") or {})
                            if feats.get("idm"):
                                real.append(np.asarray(feats["idm"]["gt"]))
                                fake.append(np.asarray(feats["idm"]["model"]))
                                ctx.append(np.asarray(feats["idm"]["context"]))
                    if not real or sum(len(r) for r in real) < 4:
                        continue
                    r, f, c = np.concatenate(real), np.concatenate(fake), np.concatenate(ctx)
                    rows = {"model": [], "copy_last": []}
                    for h, sec in enumerate(horizons):
                        rows["model"].append({"horizon_s": sec, **kid_against_floor(r[:, h], f[:, h], seed=self.seed)})
                        rows["copy_last"].append({"horizon_s": sec, **kid_against_floor(r[:, h], c, seed=self.seed)})
                    out.setdefault(group, {}).setdefault(mode, {})[arm] = rows
        return out

    def _horizons(self, group: str, mode: str, arm: str | None = None) -> list[float] | None:
        """The horizons of `arm`'s files (any arm's when None) in this group and mode."""
        for (a, s), files in self.loaded.items():
            if arm is not None and a != arm:
                continue
            for env in self.groups[group]:
                if (env, mode) in files["visual"]:
                    return list(files["visual"][(env, mode)]["horizons_s"])
        return None

    def _set_statistic(self, results: dict, baselines: dict, group: str, mode: str, metric: str,
                       h_of: dict[str, list[float]]) -> None:
        """FID and the feature distances: statistics of a whole sample set, reported per environment and
        seed, without a CI; the baselines' from the first arm's files (they do not depend on the seed)."""
        def rows_of(arm: str, stream: str, seeds) -> list[dict] | None:
            horizons, per_file = h_of[arm], []
            for s in seeds:
                for env in self.groups[group]:
                    data = self.loaded[(arm, s)]["visual"].get((env, mode))
                    entry = (data or {}).get("models", {}).get(stream, {}).get("results", {}).get(metric)
                    if entry is not None:
                        per_file.append(entry["per_horizon"])
            if not per_file:
                return None
            rows = []
            for k, h in enumerate(horizons):
                values = [p[k]["mean"] for p in per_file if p[k].get("mean") is not None]
                rows.append({"horizon_s": h, "mean": float(np.mean(values)) if values else None, "ci_low": None,
                             "ci_high": None, "n_values": len(values),
                             "note": "set statistic (mean over environments and seeds), no per-sample CI"})
            return rows

        for arm in self.arms:
            rows = rows_of(arm, "model", self.seeds_of[arm])
            if rows is not None:
                results.setdefault(arm, {}).setdefault(group, {}).setdefault(mode, {})[metric] = {
                    "status": "ok", "per_horizon": rows}
        first = self.reference if self.reference in self.arms else self.arms[0]
        for base in ("copy_last", "mean_frame"):
            rows = rows_of(first, base, self.seeds_of[first][:1])
            if rows is not None:
                baselines.setdefault(base, {}).setdefault(group, {}).setdefault(mode, {})[metric] = {
                    "status": "ok", "per_horizon": rows}

    def _trajectory(self, kind: str, key_fields: tuple[str, ...], higher_map: dict[str, bool],
                    horizon_field: str) -> tuple[dict, dict]:
        """Planning (kind "plan") or closed loop: per arm / group / horizon seconds / metric."""
        results, diffs = {}, {}
        for group in self.groups:
            per: dict[str, dict[int, dict[str, dict]]] = {}
            for arm in self.arms:
                for s in self.seeds_of[arm]:
                    recs: dict[str, dict] = {}
                    for env in self.groups[group]:
                        data = self.loaded[(arm, s)][kind].get(env)
                        if data is not None:
                            items = data["samples"] if kind == "plan" else data["episodes"]
                            recs.update(_records(items, key_fields, env))
                    if recs:
                        per.setdefault(arm, {})[s] = recs
            for arm, seeds in per.items():
                first = next(iter(next(iter(seeds.values())).values()))
                for metric in first["metrics"]:
                    for frames in sorted({r[horizon_field] for recs in seeds.values() for r in recs.values()}):
                        sec = f"{frames / 4:g}"
                        units = {s: {k: np.array([_num(r["metrics"][metric])]) for k, r in recs.items()
                                     if r[horizon_field] == frames} for s, recs in seeds.items()}
                        stat = self._stat(units)
                        if stat is not None:
                            results.setdefault(arm, {}).setdefault(group, {}).setdefault(sec, {})[metric] = stat[0]
                        for a, b in self.pairs:
                            if a != arm or b not in per:
                                continue
                            b_units = {s: {k: np.array([_num(r["metrics"][metric])]) for k, r in recs.items()
                                           if r[horizon_field] == frames} for s, recs in per[b].items()}
                            d = self._paired(units, b_units, higher_map.get(metric, False))
                            if d is not None:
                                diffs.setdefault(f"{a}-{b}", {}).setdefault(group, {}).setdefault(sec, {})[
                                    metric] = d[0]
        return results, diffs


def _columns(per_seed: dict[int, dict], columns: list[int]) -> dict[int, dict]:
    """Per-seed unit dictionaries restricted to the given horizon columns."""
    return {s: {u: v[columns] for u, v in units.items()} for s, units in per_seed.items()}


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def _with_h(horizons: Sequence[float], rows: Sequence[dict]) -> list[dict]:
    return [{"horizon_s": h, **r} for h, r in zip(horizons, rows)]


def build_summary(runs: Sequence[EvalRun], env_groups: dict[str, list[str]], *, reference: str = "parallel",
                  contrasts: Sequence[tuple[str, str]] = (), seed: int = 0, n_boot: int = 2000,
                  extra: dict | None = None) -> dict:
    """The summary dict (see module docstring); `extra` (profile, arms, timing) is merged in. `contrasts`:
    (A, B) arm pairs whose paired differences come first, before every arm - `reference`."""
    if not runs:
        raise ValueError("no evaluated runs to summarise")
    b = _Builder(runs, env_groups, reference=reference, seed=seed, n_boot=n_boot, contrasts=contrasts)
    results, baselines, diffs, vs_base = b.visual()
    plan, plan_diffs = b._trajectory("plan", ("frames", "index"), PLAN_HIGHER, "frames")
    closed, closed_diffs = b._trajectory("closed_loop", ("goal_frames", "index"), CLOSED_HIGHER, "goal_frames")
    # the gate judges each model under the profile's sampler; sampler variants stop at shorter horizons
    following = action_following(b.loaded, {a: v for a, v in b.seeds_of.items() if "@" not in a}, env_groups,
                                 vs_base, seed=seed, n_boot=n_boot)
    return {
        "schema": SCHEMA,
        **(extra or {}),
        "statistics": {"level": LEVEL, "n_boot": n_boot, "bootstrap_seed": seed,
                       "method": "two-level percentile bootstrap: seeds, then samples within each seed; "
                                 "paired differences pair the same sample of the same seed",
                       "reference_arm": reference, "contrasts": [f"{a}-{c}" for a, c in b.pairs],
                       "seed_spread": "seed_means / seed_sd: each seed's mean and their standard deviation",
                       "min_samples_for_a_verdict": MIN_N_VERDICT},
        "environments": env_groups,
        "seeds": {a: b.seeds_of[a] for a in b.arms},
        "absent_metrics": b.absent,
        "visual": results,
        "baselines": baselines,
        "differences": diffs,
        "vs_baselines": vs_base,
        "action_following": following,
        "distances": {"metric": "idm_kid pooled over environments and seeds, beside the real-vs-real floor at the "
                                "same n (random half splits; metrics.feature_distance.kid_against_floor)",
                      "groups": b.distances()},
        "planning": plan,
        "planning_differences": plan_diffs,
        "closed_loop": closed,
        "closed_loop_differences": closed_diffs,
    }
