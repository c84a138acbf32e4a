"""The markdown tables of docs/RESULTS.md, printed from a demo run's summary.json.

    python experiments/results_tables.py DEMO_DIR [--mean-horizons 1,4,16]

Prints, for the rollout mode:
- every paired difference A - B (the profile's contrasts first, then arm - continued parallel) per
  horizon, training environments pooled and held out, for PSNR, SSIM and the two IDM action errors
  (bold: the 95% CI excludes zero; "sd": the spread of the per-seed means);
- every arm's means next to the baselines (PSNR / idm_action_error / idm_fd) at a few horizons;
- the planning and closed-loop means per arm, and the policies' rows (the paper's 2 s table), if any.
Labels are the arms' labels in summary.json. Numbers are rounded for reading; summary.json has them all.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

DIGITS = {"psnr": 2, "ssim": 3, "idm_action_error": 3, "idm_action_error_cond": 3}
GROUPS = (("train_envs", "training environments pooled"), ("world_heldout", "held out (world_heldout)"))


def _mode(summary: dict) -> str:
    modes = next(iter(summary["visual"].values()))["train_envs"]
    return next(m for m in modes if m.startswith("rollout"))


def _signed(e: dict, d: int) -> str:
    if e.get("ci_low") is None:
        return f"{e['mean']:+.{d}f} (no CI)"
    cell = f"{e['mean']:+.{d}f} [{e['ci_low']:+.{d}f}, {e['ci_high']:+.{d}f}]"
    return f"**{e['mean']:+.{d}f}** [{e['ci_low']:+.{d}f}, {e['ci_high']:+.{d}f}]" if e.get("excludes_zero") else cell


def label(summary: dict, arm: str) -> str:
    return summary.get("arms", {}).get(arm, {}).get("label") or arm


def _pair_label(summary: dict, key: str) -> str:
    a, b = key.split("-", 1)  # arm names have no "-"; a sampler variant is ARM@VARIANT
    return f"{label(summary, a)} − {label(summary, b)}"


def difference_tables(summary: dict) -> str:
    """Every paired difference in summary.json's order (the profile's contrasts first), with the standard
    deviation of the per-seed means beside each interval when there are several seeds."""
    mode = _mode(summary)
    out = []
    for group, title in GROUPS:
        for metric, d in DIGITS.items():
            rows, horizons = [], []
            for key, block in summary["differences"].items():
                per_h = block.get(group, {}).get(mode, {}).get(metric)
                if not per_h:
                    continue
                if len(per_h) > len(horizons):
                    horizons = [r["horizon_s"] for r in per_h]
                cells = [_signed(r, d) + (f" sd {r['seed_sd']:.{d}f}" if r.get("seed_sd") is not None else "")
                         for r in per_h]
                rows.append((_pair_label(summary, key), cells))
            if rows:
                out.append(f"{metric}, A − B (paired), {title}\n")
                out.append("| A − B | " + " | ".join(f"{h:g} s" for h in horizons) + " |")
                out.append("|---|" + "---|" * len(horizons))
                out += [f"| {name} | " + " | ".join(cells + ["–"] * (len(horizons) - len(cells))) + " |"
                        for name, cells in rows] + [""]
    return "\n".join(out)


def _mean_at(entry: dict | None, h: float, d: int) -> str:
    for r in (entry or {}).get("per_horizon", []):
        if r["horizon_s"] == h and r.get("mean") is not None:
            return f"{r['mean']:.{d}f}"
    return "—"


def means_table(summary: dict, horizons: list[float]) -> str:
    mode = _mode(summary)
    out = []
    for group, title in GROUPS:
        out.append(f"Means, {title} (PSNR dB / idm_action_error / idm_fd, a set distance without CI):\n")
        out.append("| stream | " + " | ".join(f"{h:g} s" for h in horizons) + " |")
        out.append("|---|" + "---|" * len(horizons))
        streams = [(label(summary, a), summary["visual"][a]) for a in summary["visual"]]
        streams += [(b.replace("_", " "), summary["baselines"][b]) for b in ("copy_last", "mean_frame")]
        for name, block in streams:
            g = block.get(group, {}).get(mode, {})
            cells = [f"{_mean_at(g.get('psnr'), h, 2)} / {_mean_at(g.get('idm_action_error'), h, 3)} / "
                     f"{_mean_at(g.get('idm_fd'), h, 1)}" for h in horizons]
            out.append(f"| {name} | " + " | ".join(cells) + " |")
        first = next(iter(summary["visual"].values())).get(group, {}).get(mode, {})
        out.append("| true future (action-error floor) | " + " | ".join(
            f"— / {_mean_at(first.get('idm_action_floor'), h, 3)} / —" for h in horizons) + " |")
        out.append("")
    return "\n".join(out)


def _task_means(block: dict, metrics: tuple[str, ...], group: str) -> list[tuple[str, str]]:
    """[(goal horizon, "m1 / m2")] of one arm's {group: {horizon: {metric: entry}}}."""
    cells = []
    for horizon, per_metric in block.get(group, {}).items():
        parts = [per_metric.get(m) for m in metrics]
        cells.append((horizon, " / ".join("—" if not e or e.get("mean") is None else f"{e['mean']:.2f}" for e in parts)))
    return cells


def planning_tables(summary: dict) -> str:
    out = []
    for key, metrics, title in (("planning", ("ate", "rpe"), "Open-loop planning, ATE / RPE (spacing units)"),
                                ("closed_loop", ("success", "spl"), "Closed loop, success / SPL")):
        block = summary.get(key, {})
        if not block:
            continue
        horizons = [h for h, _ in _task_means(next(iter(block.values())), metrics, "train_envs")]
        out.append(f"{title}, per goal horizon:\n")
        out.append("| arm | environment | " + " | ".join(f"{h} s" for h in horizons) + " |")
        out.append("|---|---|" + "---|" * len(horizons))
        for arm, per_group in block.items():
            for group in per_group:
                out.append(f"| {label(summary, arm)} | {group} | " +
                           " | ".join(c for _, c in _task_means(per_group, metrics, group)) + " |")
        out.append("")
    return "\n".join(out)


def policy_tables(summary: dict) -> str:
    out = []
    for key, metrics, title in (("policy_planning", ("ate", "rpe"), "The paper's 2 s table, ATE / RPE (spacing units)"),
                                ("policy_closed_loop", ("success", "spl"), "Policies driving the closed loop, success / SPL")):
        block = summary.get(key)
        if not block:
            continue
        rows = block.get("rows", block)
        envs = list(rows)
        out.append(f"{title}:\n")
        out.append("| row | goal | " + " | ".join(envs) + " |")
        out.append("|---|---|" + "---|" * len(envs))
        names = list(next(iter(rows.values())))
        for name in names:
            for horizon in rows[envs[0]][name]:
                cells = []
                for env in envs:
                    m = rows[env].get(name, {}).get(horizon, {}).get("metrics", {})
                    cells.append(" / ".join("—" if m.get(x, {}).get("mean") is None else f"{m[x]['mean']:.2f}"
                                            for x in metrics))
                out.append(f"| {name} | {horizon} s | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def planning_power(summary: dict, spacing_m: float) -> str:
    """The ATE difference the planning pairs detect (80% power, two-sided 5%), from each paired difference's
    CI: SD ~ (ci_high - ci_low) / (2 x 1.96) x sqrt(n), detectable = (1.96 + 0.84) x SD / sqrt(n)."""
    out = ["Planning power (training environments pooled; spacing units, and metres at the mean spacing "
           f"{spacing_m:.3f} m):\n", "| difference | goal | n pairs | SD of paired ATE differences | detectable (80% power) |",
           "|---|---|---|---|---|"]
    for key, block in summary.get("planning_differences", {}).items():
        for horizon, per_metric in block.get("train_envs", {}).items():
            e = per_metric.get("ate") if isinstance(per_metric, dict) else None
            if not e or e.get("ci_low") is None:
                continue
            n = e["n"]
            sd = (e["ci_high"] - e["ci_low"]) / (2 * 1.96) * n ** 0.5
            det = 2.80 * sd / n ** 0.5
            out.append(f"| {key} | {horizon} s | {n} | {sd:.2f} ({sd * spacing_m:.2f} m) | {det:.2f} ({det * spacing_m:.2f} m) |")
    return "\n".join(out + [""])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("demo_dir")
    ap.add_argument("--mean-horizons", default="1,4,16")
    ap.add_argument("--spacing", type=float, default=(0.25 + 0.32 + 0.28) / 3,
                    help="metres per spacing unit for the power table (default: the world's training envs' mean)")
    args = ap.parse_args()
    summary = json.loads((Path(args.demo_dir) / "summary.json").read_text())
    print(difference_tables(summary))
    print(means_table(summary, [float(h) for h in args.mean_horizons.split(",")]))
    print(planning_tables(summary))
    print(planning_power(summary, args.spacing))
    print(policy_tables(summary))


if __name__ == "__main__":
    main()
