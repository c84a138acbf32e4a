"""summary.json's action following: the counterfactual-action response of every arm, pooled, and its gate.

From each rollout evaluation's `action_response.per_sample` (arforcing.evaluation.action_response),
per environment group, arm, horizon and counterfactual (mirrored, zero motion):

    response_turning / response_all   PSNR(true actions) - PSNR(counterfactual), paired per observation,
                                      on the turning observations (|sum dyaw| > 0.3 rad) or all of them
    output_difference, frame_change   mean |out(true) - out(cf)| next to mean |out(true) - last frame|

with the same two-level bootstrap (seeds, then observations) as every other statistic, and the
world's re-render of the same paths as the reference (it does not depend on the arm).

The gate says whether a model follows its actions well enough for its other numbers to mean
something. Per arm and group, all of:
    - mirrored response on turning observations at `response_at_s`: mean >= `min_response_db` and
      CI low >= `min_response_ci_low_db`;
    - world-trained IDM action error below copy-last's (paired CI < 0) at every horizon in `idm_at_s`;
    - PSNR above copy-last's (paired CI > 0) at `psnr_at_s`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from arforcing.evaluation.action_response import COUNTERFACTUALS, TURN_THRESHOLD_RAD
from arforcing.evaluation.stats import hierarchical_bootstrap


@dataclass(frozen=True)
class Gate:
    response_at_s: tuple[float, ...] = (2.0,)
    min_response_db: float = 3.0
    min_response_ci_low_db: float = 1.0
    idm_at_s: tuple[float, ...] = (1.0, 2.0, 4.0)
    psnr_at_s: tuple[float, ...] = (1.0,)


def _arrays(per_seed_blocks: dict[int, list[dict]], key: str) -> dict[int, np.ndarray]:
    out = {}
    for s, blocks in per_seed_blocks.items():
        rows = [np.asarray(b[key], dtype=np.float64) for b in blocks if key in b]
        if rows:
            out[s] = np.concatenate(rows)
    return out


def _pooled(per_seed: dict[int, np.ndarray], mask: dict[int, np.ndarray] | None, horizons, seed: int,
            n_boot: int) -> list[dict]:
    rows = []
    for h, sec in enumerate(horizons):
        groups = []
        for s, arr in per_seed.items():
            col = arr[:, h] if mask is None else arr[mask[s][:, h], h]
            col = col[np.isfinite(col)]
            if len(col):
                groups.append(col[:, None])
        stat = hierarchical_bootstrap(groups, seed=seed, n_boot=n_boot)[0] if groups else \
            {"mean": None, "ci_low": None, "ci_high": None, "n": 0, "n_seeds": 0}
        rows.append({"horizon_s": sec, **stat})
    return rows


def response_block(per_seed_blocks: dict[int, list[dict]], horizons, *, prefix: str = "", seed: int = 0,
                   n_boot: int = 2000) -> dict | None:
    """Pooled response statistics of one arm (prefix "") or of the world reference ("world_")."""
    true = _arrays(per_seed_blocks, f"{prefix}psnr_true")
    if not true:
        return None
    turn = _arrays(per_seed_blocks, "turn")
    turning = {s: t > TURN_THRESHOLD_RAD for s, t in turn.items()}
    out: dict = {"n_turning": [int(sum(m[:, h].sum() for m in turning.values())) for h in range(len(horizons))]}
    for kind in COUNTERFACTUALS:
        cf = _arrays(per_seed_blocks, f"{prefix}psnr_{kind}")
        diff = {s: true[s] - cf[s] for s in true}
        out[kind] = {"response_turning": _pooled(diff, turning, horizons, seed, n_boot),
                     "response_all": _pooled(diff, None, horizons, seed, n_boot),
                     "output_difference": _pooled(_arrays(per_seed_blocks, f"{prefix}out_diff_{kind}"), None,
                                                  horizons, seed, n_boot)}
    out["frame_change"] = _pooled(_arrays(per_seed_blocks, f"{prefix}frame_change"), None, horizons, seed, n_boot)
    return out


def _at(rows: list[dict] | None, sec: float) -> dict | None:
    for r in rows or []:
        if abs(float(r["horizon_s"]) - sec) < 1e-9:
            return r
    return None


def gate_verdict(response: dict | None, vs_base: dict, arm: str, group: str, mode: str, gate: Gate) -> dict:
    """Per criterion: the number it rests on and whether it passes; `passes` is all of them."""
    checks = []
    for sec in gate.response_at_s:
        r = _at((response or {}).get("mirrored", {}).get("response_turning"), sec)
        ok = bool(r and r["mean"] is not None and r["ci_low"] is not None and r["mean"] >= gate.min_response_db
                  and r["ci_low"] >= gate.min_response_ci_low_db)
        checks.append({"criterion": f"mirrored response on turning observations at {sec:g} s >= "
                                    f"{gate.min_response_db:g} dB, CI low >= {gate.min_response_ci_low_db:g} dB",
                       "value": r, "passes": ok})
    cmp = vs_base.get(f"{arm}-copy_last", {}).get(group, {}).get(mode, {})
    for metric, secs, want in (("idm_action_error", gate.idm_at_s, "below"), ("psnr", gate.psnr_at_s, "above")):
        for sec in secs:
            r = _at(cmp.get(metric), sec)
            ok = bool(r and r.get("ci_low") is not None and (r["ci_high"] < 0 if want == "below" else r["ci_low"] > 0))
            checks.append({"criterion": f"{metric} {want} copy-last's at {sec:g} s (paired CI excludes 0)",
                           "value": r, "passes": ok})
    return {"passes": all(c["passes"] for c in checks), "checks": checks}


def rollout_modes(loaded: dict, envs) -> list[str]:
    """The rollout-mode names evaluated on any of `envs` in loaded[(arm, seed)]["visual"][(env, mode)]."""
    return sorted({m for files in loaded.values() for (e, m) in files["visual"] if e in envs and m.startswith("rollout")})


def action_following(loaded: dict, seeds_of: dict[str, list[int]], groups: dict[str, list[str]], vs_base: dict, *,
                     gate: Gate = Gate(), seed: int = 0, n_boot: int = 2000) -> dict:
    """summary.json's `action_following`: loaded[(arm, seed)]["visual"][(env, mode)] = eval JSON."""
    out: dict = {"gate": asdict(gate), "groups": {}}
    arms = list(seeds_of)
    for group, envs in groups.items():
        for mode in rollout_modes(loaded, envs):
            entry: dict = {"arms": {}, "world": None, "horizons_s": None}
            for arm in arms:
                blocks: dict[int, list[dict]] = {}
                for s in seeds_of[arm]:
                    for env in envs:
                        data = loaded[(arm, s)]["visual"].get((env, mode))
                        block = (data or {}).get("action_response") or {}
                        if block.get("per_sample"):
                            blocks.setdefault(s, []).append(block["per_sample"])
                            entry["horizons_s"] = list(block.get("horizons_s") or data["horizons_s"])
                if not blocks:
                    continue
                resp = response_block(blocks, entry["horizons_s"], seed=seed, n_boot=n_boot)
                entry["arms"][arm] = {"response": resp,
                                      "gate": gate_verdict(resp, vs_base, arm, group, mode, gate)}
                if entry["world"] is None:  # the world does not depend on the arm: one seed carries it
                    first = {min(blocks): blocks[min(blocks)]}
                    entry["world"] = response_block(first, entry["horizons_s"], prefix="world_", seed=seed,
                                                    n_boot=n_boot)
            if entry["arms"]:
                out["groups"].setdefault(group, {})[mode] = entry
    out["all_pass"] = {arm: all(m["arms"][arm]["gate"]["passes"] for g in out["groups"].values() for m in g.values()
                                if arm in m["arms"]) for arm in arms}
    return out
