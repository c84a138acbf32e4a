"""The demo's headline section of the report: summary.json rendered as plots and tables.

The per-run sections below it show one (arm, seed) evaluation at a time; this section shows what
the demo's question is about, pooled over seeds exactly as summary.json computed it (arforcing.demo.
summary): per environment, mode and metric, every arm's mean with its 95% CI next to the trivial
baselines, then the profile's contrasts and each arm minus the reference arm (paired, same samples and
seeds; with several seeds the standard deviation of the per-seed means beside each CI), each arm minus
each baseline, and the planning and closed-loop differences. Nothing is recomputed here.
"""

from __future__ import annotations

from typing import Sequence

from arforcing.metrics import METRICS
from arforcing.report.fragments import data_uri
from arforcing.report.fragments import esc as _esc
from arforcing.report.plots import Series, metric_plot

# the pixel and learned metrics, then the world-trained ones that do not reward blur
_SUMMARY_METRICS = ("psnr", "ssim", "lpips", "dreamsim", "fid", "idm_action_error", "idm_action_error_cond",
                    "idm_action_floor", "idm_fd",
                    "idm_kid", "idm_fd_ctx")


def _interval(e: dict | None, signed: bool = False) -> str:
    if not e or e.get("mean") is None:
        return '<td class="absent">absent</td>'
    sign = "+" if signed else ""
    mean = f"{e['mean']:{sign}.3f}"
    if e.get("ci_low") is None:
        return f"<td>{mean} <span class=\"note\">(no CI)</span></td>"
    cls = ""
    if signed and e.get("excludes_zero"):
        cls = "better" if e.get("verdict") == "A better" else "worse"
    spread = f' sd<sub>seeds</sub> {e["seed_sd"]:.3f}' if e.get("seed_sd") is not None else ""
    return (f'<td class="{cls}" title="{_esc(e.get("verdict", ""))}">{mean} <span class="note">'
            f'[{e["ci_low"]:{sign}.3f}, {e["ci_high"]:{sign}.3f}]{spread}</span></td>')


def _per_horizon(block: dict, name: str, env: str, mode: str, metric: str) -> list[dict] | None:
    entry = block.get(name, {}).get(env, {}).get(mode, {}).get(metric)
    if not entry:
        return None
    if isinstance(entry, list):  # differences: a list of per-horizon entries
        return entry
    return entry["per_horizon"] if entry.get("status") == "ok" else None


def _label(summary: dict, arm: str) -> str:
    return summary.get("arms", {}).get(arm, {}).get("label") or arm


def _visual_block(summary: dict, env: str, mode: str, metric: str, horizons: Sequence[float]) -> str:
    info = METRICS[metric]
    rows: list[tuple[str, str | None, list[dict]]] = []
    for arm in summary.get("visual", {}):
        res = _per_horizon(summary["visual"], arm, env, mode, metric)
        if res:
            rows.append((_label(summary, arm), None, res))
    for base in summary.get("baselines", {}):
        res = _per_horizon(summary["baselines"], base, env, mode, metric)
        if res:
            rows.append((base, base, res))
    if not rows:
        return ""
    series = [Series(label, [r["horizon_s"] for r in res], [r.get("mean") for r in res],
                     [r.get("ci_low") for r in res], [r.get("ci_high") for r in res], base) for label, base, res in rows]
    png = metric_plot(series, info.label, f"{env} {mode}: {info.label}", higher_is_better=info.higher_is_better)
    head = "".join(f"<th>{h:g} s</th>" for h in horizons)
    body = "".join(
        f'<tr class="{"baseline" if base else "model"}"><td class="label">{_esc(label)}</td>'
        f'{"".join(_interval(r) for r in res)}<td>{res[0].get("n", "")}</td></tr>' for label, base, res in rows)
    diffs = []
    for block_name, title in (("differences", "arm − arm"), ("vs_baselines", "arm − baseline")):
        for pair in summary.get(block_name, {}):
            res = _per_horizon(summary[block_name], pair, env, mode, metric)
            if res:
                diffs.append(f'<tr><td class="label">{_esc(pair)}</td><td class="label">{title}</td>'
                             f'{"".join(_interval(r, signed=True) for r in res)}</tr>')
    diff_table = ""
    if diffs:
        diff_table = (f'<table class="summary-differences" data-metric="{metric}"><tr><th class="label">A − B</th>'
                      f'<th class="label">kind</th>{head}</tr>{"".join(diffs)}</table>')
    return (f'<h4>{_esc(info.label)} ({"higher" if info.higher_is_better else "lower"} is better)</h4>'
            f'<figure><img class="metric-plot" alt="{_esc(info.label)} vs horizon, all arms" '
            f'src="{data_uri(png, "image/png")}"><figcaption>mean over seeds of per-seed means, 95% CI '
            f'(seeds-then-samples bootstrap)</figcaption></figure>'
            f'<table class="summary-means" data-metric="{metric}"><tr><th class="label">arm / baseline</th>{head}'
            f'<th>n</th></tr>{body}</table>{diff_table}')


def _task_block(summary: dict, means_key: str, diff_key: str, title: str) -> str:
    return _task_table(summary, summary.get(means_key, {}), summary.get(diff_key, {}), title, means_key)


def _policy_block(summary: dict, rows_by_env: dict, title: str, css: str) -> str:
    """The policies' rows ({env: {row: per-goal summary}}) as a planning-style table."""
    means: dict = {}
    for env, per_row in rows_by_env.items():
        for row, horizons in per_row.items():
            means.setdefault(row, {})[env] = {h: e["metrics"] for h, e in horizons.items()}
    return _task_table(summary, means, {}, title, css)


def _task_table(summary: dict, means: dict, diffs: dict, title: str, css: str) -> str:
    rows = []
    for kind, block in (("arm", means), ("difference", diffs)):
        for name, per_env in block.items():
            for env, per_h in per_env.items():
                for horizon, per_metric in per_h.items():
                    cells = "".join(f'<td class="label">{_esc(m)}</td>{_interval(e, signed=kind == "difference")}'
                                    for m, e in per_metric.items())
                    label = _label(summary, name) if kind == "arm" else name
                    rows.append(f'<tr><td class="label">{_esc(label)}</td><td class="label">{_esc(env)}</td>'
                                f'<td>{_esc(horizon)} s</td>{cells}</tr>')
    if not rows:
        return ""
    return (f'<h3>{_esc(title)}</h3><table class="summary-{css}"><tr><th class="label">arm / A − B</th>'
            f'<th class="label">environment</th><th>goal</th><th colspan="99" class="label">metric, mean [95% CI]'
            f'</th></tr>{"".join(rows)}</table>')


def _following_block(summary: dict) -> str:
    """Does each arm follow its actions? The counterfactual response per horizon, the world's beside it."""
    following = summary.get("action_following", {})
    parts = []
    for group, modes in following.get("groups", {}).items():
        for mode, entry in modes.items():
            horizons = entry.get("horizons_s") or []
            head = "".join(f"<th>{h:g} s</th>" for h in horizons)
            rows = []
            for name, resp, verdict in [*((_label(summary, a), e["response"], e["gate"]) for a, e in entry["arms"].items()),
                                         ("the world, re-rendered", entry.get("world"), None)]:
                if not resp:
                    continue
                for key, what in (("response_turning", "mirrored, turning"), ("response_all", "mirrored, all")):
                    cells = "".join(_interval(r, signed=True) for r in resp["mirrored"][key])
                    rows.append(f'<tr><td class="label">{_esc(name)}</td><td class="label">{what}</td>{cells}</tr>')
                cells = "".join(_interval(r, signed=True) for r in resp["zero"]["response_all"])
                rows.append(f'<tr><td class="label">{_esc(name)}</td><td class="label">zero motion, all</td>{cells}</tr>')
                cells = "".join(f"<td>{o['mean']:.4f} / {c['mean']:.4f}</td>" if o["mean"] is not None else
                                '<td class="absent">absent</td>'
                                for o, c in zip(resp["mirrored"]["output_difference"], resp["frame_change"]))
                gate = "" if verdict is None else (" · gate " + ("passes" if verdict["passes"] else "fails"))
                rows.append(f'<tr><td class="label">{_esc(name)}</td><td class="label">|true − mirrored| / '
                            f'|true − last frame|{gate}</td>{cells}</tr>')
            parts.append(f'<h3 id="following-{_esc(group)}-{_esc(mode)}">Action following · {_esc(group)} · '
                         f'{_esc(mode)}</h3><table class="summary-following"><tr><th class="label">model</th>'
                         f'<th class="label">PSNR(true actions) − PSNR(counterfactual), dB [95% CI]</th>{head}</tr>'
                         f'{"".join(rows)}</table>')
    if parts:
        parts.insert(0, '<p class="note">Each model is rolled out from the same context with the same noise under '
                        'the true actions, mirrored actions (a left turn becomes a right turn) and no motion. 0 dB: '
                        'the frames do not depend on the action. Turning: |Σ dyaw| &gt; 0.3 rad by that horizon.</p>')
    return "".join(parts)


def summary_section(summary: dict) -> str:
    """HTML for a demo summary.json (see arforcing.demo.summary); "" when it holds no results."""
    visual = summary.get("visual", {})
    if not visual:
        return ""
    any_arm = next(iter(visual.values()))
    envs = list(any_arm)
    stats = summary.get("statistics", {})
    parts = [
        '<h2 id="summary">Demo summary: all arms, pooled over seeds</h2>',
        f'<p class="note">reference arm {_esc(stats.get("reference_arm", "parallel"))}; {_esc(stats.get("method", ""))}'
        f' ({stats.get("n_boot", "?")} replicates, level {stats.get("level", "?")}). Green: A significantly '
        f'better, red: significantly worse (95% CI excludes zero, n ≥ {stats.get("min_samples_for_a_verdict", "?")}).'
        '</p>',
    ]
    for note in summary.get("notes", []):
        parts.append(f'<p class="note">{_esc(note)}</p>')
    parts.append(_following_block(summary))
    for env in envs:
        for mode, per_metric in any_arm[env].items():
            first = next((e for e in per_metric.values() if e.get("status") == "ok"), None)
            if first is None:
                continue
            horizons = [r["horizon_s"] for r in first["per_horizon"]]
            blocks = [_visual_block(summary, env, mode, m, horizons) for m in _SUMMARY_METRICS if m in per_metric]
            parts.append(f'<h3 id="summary-{_esc(env)}-{_esc(mode)}">{_esc(env)} · {_esc(mode)}</h3>{"".join(blocks)}')
    for metric, reason in summary.get("absent_metrics", {}).items():
        parts.append(f'<p class="absent">{_esc(metric)} absent: {_esc(reason)}</p>')
    parts.append(_task_block(summary, "planning", "planning_differences", "Open-loop planning (per goal horizon)"))
    parts.append(_task_block(summary, "closed_loop", "closed_loop_differences", "Closed loop in the world"))
    policies = summary.get("policy_planning")
    if policies:
        title = f"Navigation policies: open-loop planning (NoMaD proposals ranked by {policies.get('world_model')})"
        parts.append(_policy_block(summary, policies.get("rows", {}), title, "policy-planning"))
    if summary.get("policy_closed_loop"):
        parts.append(_policy_block(summary, summary["policy_closed_loop"], "Navigation policies: closed loop",
                                   "policy-closed-loop"))
    return "".join(parts)
