"""The terminal summary of a demo run: per environment and mode, every arm, baselines, differences.

Cells are `mean [ci_low, ci_high]`; a paired difference whose 95% CI excludes zero is marked `*`
with the direction (`+` = A is better than B by the metric's own sense), followed with several seeds by
`sd` (the standard deviation of the per-seed means).
"""

from __future__ import annotations

from typing import Sequence

from arforcing.demo.summary import TRAIN_GROUP
from arforcing.metrics import METRICS

TABLE_METRICS = ("psnr", "ssim", "lpips", "dreamsim", "idm_action_error")


def _cell(entry: dict | None, digits: int = 3) -> str:
    if not entry or entry.get("mean") is None:
        return "absent"
    if entry.get("ci_low") is None:
        return f"{entry['mean']:.{digits}f} (no CI)"
    return f"{entry['mean']:.{digits}f} [{entry['ci_low']:.{digits}f},{entry['ci_high']:.{digits}f}]"


def _diff_cell(entry: dict | None, digits: int = 3) -> str:
    if not entry or entry.get("mean") is None:
        return "absent"
    if entry.get("ci_low") is None:
        return f"{entry['mean']:+.{digits}f} (no CI)"
    mark = ""
    if entry.get("excludes_zero"):
        mark = " *+" if entry.get("verdict") == "A better" else " *-"
    spread = f" sd {entry['seed_sd']:.{digits}f}" if entry.get("seed_sd") is not None else ""
    return f"{entry['mean']:+.{digits}f} [{entry['ci_low']:+.{digits}f},{entry['ci_high']:+.{digits}f}]{mark}{spread}"


def _rows_for(block: dict, group: str, mode: str, metric: str) -> list[dict] | None:
    entry = block.get(group, {}).get(mode, {}).get(metric)
    if not entry or entry.get("status") != "ok":
        return None
    return entry["per_horizon"]


def _format_grid(title: str, horizons: Sequence[float], rows: list[tuple[str, list[str]]]) -> str:
    header = ["", *[f"{h:g}s" for h in horizons]]
    # a row under a sampler variant may stop at an earlier horizon (its horizons are a prefix)
    table = [header] + [[label, *cells, *[""] * (len(horizons) - len(cells))] for label, cells in rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    lines = [title] + ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
                       for r in table]
    return "\n".join(lines)


def _longest(horizons: list[float] | None, rows: list[dict]) -> list[float]:
    found = [x["horizon_s"] for x in rows]
    return found if horizons is None or len(found) > len(horizons) else horizons


def default_groups(summary: dict) -> list[str]:
    """The pooled training environments (when there are several) and every held-out environment."""
    envs = summary.get("environments", {})
    if TRAIN_GROUP not in envs:
        return list(envs)
    return [g for g, members in envs.items() if g == TRAIN_GROUP or members[0] not in envs[TRAIN_GROUP]]


def format_summary(summary: dict, metrics: Sequence[str] = TABLE_METRICS, groups: Sequence[str] | None = None) -> str:
    """The text tables printed at the end of `arforcing demo` (every group is in summary.json)."""
    out = [f"note: {n}" for n in summary.get("notes", [])]
    absent = summary.get("absent_metrics", {})
    visual = summary.get("visual", {})
    groups = list(groups) if groups is not None else default_groups(summary)
    arms = list(visual)
    for group in groups:
        modes = sorted({m for arm in arms for m in visual[arm].get(group, {})})
        for mode in modes:
            for metric in metrics:
                if metric in absent or metric not in METRICS:
                    continue
                rows: list[tuple[str, list[str]]] = []
                horizons = None
                for base, block in summary.get("baselines", {}).items():
                    r = _rows_for(block, group, mode, metric)
                    if r:
                        horizons = _longest(horizons, r)
                        rows.append((f"[{base}]", [_cell(x) for x in r]))
                for arm in arms:
                    r = _rows_for(visual[arm], group, mode, metric)
                    if r:
                        horizons = _longest(horizons, r)
                        rows.append((arm, [_cell(x) for x in r]))
                for key, block in summary.get("differences", {}).items():
                    r = block.get(group, {}).get(mode, {}).get(metric)
                    if r:
                        rows.append((key.replace("-", " - "), [_diff_cell(x) for x in r]))
                if horizons is None:
                    continue
                better = "higher" if METRICS[metric].higher_is_better else "lower"
                out.append(_format_grid(f"{group} / {mode} / {metric} ({better} is better)", horizons, rows))
    following = summary.get("action_following", {})
    for group in groups:
        for mode, entry in following.get("groups", {}).get(group, {}).items():
            rows = []
            for arm, e in entry["arms"].items():
                verdict = "passes" if e["gate"]["passes"] else "fails"
                rows.append((f"{arm} (gate {verdict})", [_diff_cell(x) for x in e["response"]["mirrored"]["response_turning"]]))
            if entry.get("world"):
                rows.append(("[world re-render]", [_diff_cell(x) for x in entry["world"]["mirrored"]["response_turning"]]))
            if rows:
                out.append(_format_grid(f"{group} / {mode} / action following: PSNR(true) - PSNR(mirrored) on turning "
                                        "observations (dB; 0 = ignores its action)", entry["horizons_s"], rows))
    distances = summary.get("distances", {}).get("groups", {})
    for group in groups:
        for mode, per_arm in distances.get(group, {}).items():
            rows = [(arm, [_diff_cell({**r["model_minus_floor"], "excludes_zero": False}) for r in e["model"]])
                    for arm, e in per_arm.items()]
            first = next(iter(per_arm.values()))
            rows.append(("[copy_last]", [_diff_cell({**r["model_minus_floor"], "excludes_zero": False})
                                         for r in first["copy_last"]]))
            rows.append(("[floor: real vs real]", [_diff_cell({**r["floor"], "excludes_zero": False})
                                                   for r in first["model"]]))
            out.append(_format_grid(f"{group} / {mode} / idm_kid - real-vs-real floor (pooled, n = {first['model'][0]['n']}; "
                                    "0 = as close as the real frames; interval over half splits)",
                                    [r["horizon_s"] for r in first["model"]], rows))
    if absent:
        out.append("absent metrics (weights not available offline, reported as absent, never as 0): "
                   + "; ".join(f"{k}: {v}" for k, v in absent.items()))
    for kind in ("planning", "closed_loop"):
        block, diffs = summary.get(kind, {}), summary.get(f"{kind}_differences", {})
        lines = []
        for arm, per_group in block.items():
            for group, per_h in ((g, v) for g, v in per_group.items() if g in groups):
                for sec, per_metric in per_h.items():
                    cells = ", ".join(f"{m} {_cell(v)}" for m, v in per_metric.items())
                    lines.append(f"  {arm:16s} {group:16s} {sec:>4s}s  {cells}")
        for key, per_group in diffs.items():
            for group, per_h in ((g, v) for g, v in per_group.items() if g in groups):
                for sec, per_metric in per_h.items():
                    cells = ", ".join(f"{m} {_diff_cell(v)}" for m, v in per_metric.items())
                    lines.append(f"  {key:16s} {group:16s} {sec:>4s}s  {cells}")
        if lines:
            out.append(f"{kind.replace('_', '-')}:\n" + "\n".join(lines))
    timing = summary.get("timing", {})
    if timing:
        parts = [f"{g} {v['elapsed_s']:.0f}/{v.get('cpu_s', 0):.0f}/{v['budget_s']:.0f}"
                 for g, v in timing.get("groups", {}).items()]
        out.append(f"seconds per stage group (wall/CPU/budget): {', '.join(parts)}; total wall "
                   f"{timing.get('total_elapsed_s', 0):.0f} s, CPU {timing.get('total_cpu_s', 0):.0f} s, budget "
                   f"{timing.get('total_budget_s', 0):.0f} s")
    return "\n\n".join(out)
