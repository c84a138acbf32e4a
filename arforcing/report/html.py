"""The evaluation report: one self-contained HTML page for one or several runs.

Everything is inlined (CSS in a <style> element, plots as PNG data URIs, each rollout as one frame
strip, PNG or JPEG, see video.py); the page loads nothing from the network. Its only script is
the inline slider that steps every rollout of an example together. Sections, in order: runs, visual results
per dataset and mode (plots with CIs, tables with the paper's numbers and the baselines, paired
comparisons, drift and training-length split, side-by-side videos), planning results when a run
has planning JSON, and the commands and configs that produced every number.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from arforcing.evaluation.visual_results import compare_models
from arforcing.metrics import DEFAULT_METRICS, METRICS, WORLD_METRICS
from arforcing.report import paper
from arforcing.report.fragments import RunData, data_uri, esc, fmt, interval_cell, load_run
from arforcing.report.planning import planning_section
from arforcing.report.plots import Series, metric_plot
from arforcing.report.summary_section import summary_section
from arforcing.report.training_images import training_images_section
from arforcing.report.validation import validation_section
from arforcing.report.video import display_size, frame_strip

CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1200px;color:#222;padding:0 1em}
h1{font-size:1.6em}h2{border-bottom:2px solid #ccc;padding-bottom:.2em;margin-top:2em}h3{margin-top:1.4em}
table{border-collapse:collapse;margin:.6em 0;font-size:.85em}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}th{background:#f2f2f2}
td.label,th.label{text-align:left}tr.baseline td{color:#555;background:#fafafa}
tr.paper td{color:#7a4b00;background:#fff8e8}td.absent,p.absent{color:#b00}
.better{color:#060;font-weight:600}.worse{color:#b00;font-weight:600}
.plots{display:flex;flex-wrap:wrap;gap:1em}.plots figure{margin:0}
figcaption{font-size:.8em;color:#555}pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.8em}
.note{color:#555;font-size:.85em}
.rollout-video{margin:.6em 0 1.4em}.rollout-video .tiles{display:flex;flex-wrap:wrap;gap:.5em;margin-top:.4em}
.tile{font-size:.75em;color:#555}.frame{overflow:hidden;background:#111}
.frame img,.context-strip{image-rendering:pixelated;display:block;transform-origin:0 0;max-width:none}
.scrub{display:flex;align-items:center;gap:.6em;margin:.4em 0}.scrub input{width:min(480px,60vw)}
.scrub output{font-variant-numeric:tabular-nums;min-width:10em}
"""


# --------------------------------------------------------------------------- visual sections
def _streams(runs: Sequence[tuple[RunData, dict]]) -> list[tuple[str, str | None, dict, str]]:
    """(label, baseline key or None, stream dict, run label) for the section's rows.

    Every run's model is a row; baselines come from the first run and from any run evaluated on
    other samples (their baseline numbers differ then).
    """
    rows, seen_samples = [], []
    for run, data in runs:
        rows.append((run.label if len(runs) > 1 else "model", None, data["models"]["model"], run.label))
    for run, data in runs:
        uids = tuple(data.get("per_sample", {}).get("uids", ()))
        if uids in seen_samples:
            continue
        seen_samples.append(uids)
        suffix = f" ({run.label})" if len(runs) > 1 and len(seen_samples) > 1 else ""
        for key, entry in data["models"].items():
            if entry.get("kind") == "baseline":
                rows.append((f"{key}{suffix}", key, entry, run.label))
    return rows


def _metric_block(key: str, metric: str, runs: Sequence[tuple[RunData, dict]]) -> str:
    first = runs[0][1]
    horizons = first["horizons_s"]
    info = METRICS[metric]
    parts = [f'<h3 id="{esc(key)}-{metric}">{esc(info.label)}</h3>']
    for run, data in runs:
        skipped = data.get("skipped_metrics", {}).get(metric)
        if skipped:
            parts.append(f'<p class="absent" data-metric="{metric}">{esc(info.label)} absent in run '
                         f'{esc(run.label)}: {esc(skipped)}</p>')
    rows = [(label, base, entry["results"][metric]) for label, base, entry, _ in _streams(runs)
            if metric in entry.get("results", {})]
    if not rows:
        return "".join(parts)
    series = [Series(label, [r["horizon_s"] for r in res["per_horizon"]], [r["mean"] for r in res["per_horizon"]],
                     [r["ci_low"] for r in res["per_horizon"]], [r["ci_high"] for r in res["per_horizon"]], base)
              for label, base, res in rows]
    paper_rows = paper.long_horizon_rows(first["dataset"], metric, horizons)
    for label, values in paper_rows:
        series.append(Series(label, horizons, values, baseline="paper"))
    inside = first.get("inside_training_length")
    limit = max([h for h, ok in zip(horizons, inside) if ok], default=None) if inside else None
    png = metric_plot(series, info.label, f"{first['dataset']} {first['mode_name']}: {info.label}",
                      higher_is_better=info.higher_is_better, inside_limit_s=limit)
    parts.append(f'<figure><img class="metric-plot" data-metric="{metric}" alt="{esc(info.label)} vs horizon" '
                 f'src="{data_uri(png, "image/png")}"><figcaption>mean and bootstrap 95% CI per horizon'
                 f'{"; FID is a set statistic (no CI)" if not info.per_sample else ""}</figcaption></figure>')
    head = "".join(f"<th>{h:g} s</th>" for h in horizons)
    body = []
    for label, base, res in rows:
        cells = "".join(interval_cell(r) for r in res["per_horizon"])
        n = res["per_horizon"][0].get("n", "")
        body.append(f'<tr class="{"baseline" if base else "model"}"><td class="label">{esc(label)}</td>{cells}<td>{n}</td></tr>')
    for run, data in runs:
        if data.get("skipped_metrics", {}).get(metric):
            label = run.label if len(runs) > 1 else "model"
            body.append(f'<tr class="model"><td class="label">{esc(label)}</td>'
                        f'<td class="absent" colspan="{len(horizons) + 1}">absent (metric skipped, see above)</td></tr>')
    for label, values in paper_rows:
        cells = "".join(f"<td>{fmt(v)}</td>" for v in values)
        body.append(f'<tr class="paper"><td class="label">{esc(label)}</td>{cells}<td>–</td></tr>')
    parts.append(f'<table class="results" data-metric="{metric}"><tr><th class="label">model</th>{head}<th>n</th></tr>'
                 f'{"".join(body)}</table>')
    if paper_rows:
        parts.append(f'<p class="note">paper rows: {esc(paper.PAPER_SOURCE)}.</p>')
    return "".join(parts)


def _comparison_block(key: str, runs: Sequence[tuple[RunData, dict]],
                      pairs: Sequence[tuple[str, str]] | None = None) -> str:
    """Model minus each baseline (from the eval JSON) and run A minus run B (paired, here)."""
    horizons = runs[0][1]["horizons_s"]
    head = "".join(f"<th>{h:g} s</th>" for h in horizons)
    rows = []
    for run, data in runs:
        for name, per_metric in data.get("comparisons", {}).items():
            for metric, entries in per_metric.items():
                rows.append((f"{run.label}: {name}", metric, entries))
    by_label = {run.label: (run, data) for run, data in runs}
    if pairs is None:
        pairs = [(runs[i][0].label, runs[j][0].label) for i in range(len(runs)) for j in range(i + 1, len(runs))]
    for a, b in pairs:
        if a in by_label and b in by_label:
            for metric, entries in compare_models(by_label[a][1], by_label[b][1]).items():
                rows.append((f"{a} − {b}", metric, entries))
    if not rows:
        return ""
    body = []
    for label, metric, entries in rows:
        cells = []
        for e in entries:
            cls = "better" if e["verdict"] == "A better" else ("worse" if e["verdict"] == "A worse" else "")
            cells.append(f'<td class="{cls}" title="{esc(e["verdict"])}">{fmt(e["mean"])} '
                         f'<span class="note">[{fmt(e["ci_low"])}, {fmt(e["ci_high"])}]</span></td>')
        body.append(f'<tr><td class="label">{esc(label)}</td><td class="label">{esc(metric)}</td>{"".join(cells)}</tr>')
    return (f'<h3 id="{esc(key)}-paired">Paired differences (A − B, same samples and seeds)</h3>'
            f'<p class="note">bootstrap 95% CI over observations; green: A significantly better, red: worse.</p>'
            f'<table class="comparisons"><tr><th class="label">A − B</th><th class="label">metric</th>{head}</tr>'
            f'{"".join(body)}</table>')


def _drift_block(key: str, runs: Sequence[tuple[RunData, dict]]) -> str:
    rows = []
    for label, _, entry, _ in _streams(runs):
        for metric, res in entry.get("results", {}).items():
            d, split = res.get("drift_per_doubling"), res.get("training_length_split") or {}
            if d is None:
                continue
            rows.append(f'<tr><td class="label">{esc(label)}</td><td class="label">{esc(metric)}</td>{interval_cell(d)}'
                        f'{interval_cell(split.get("inside"))}{interval_cell(split.get("beyond"))}'
                        f'{interval_cell(split.get("beyond_minus_inside"))}</tr>')
    if not rows:
        return ""
    ltp = runs[0][1].get("len_traj_pred")
    return (f'<h3 id="{esc(key)}-drift">Drift and training length</h3>'
            f'<p class="note">drift: least-squares slope of the metric against log2(horizon), i.e. change per doubling '
            f'of the horizon. Inside/beyond: mean over horizons reachable within the training rollout length '
            f'(len_traj_pred = {esc(ltp)} frames) and beyond it; "absent" where a group is empty.</p>'
            f'<table class="drift"><tr><th class="label">model</th><th class="label">metric</th><th>drift / doubling</th>'
            f'<th>inside</th><th>beyond</th><th>beyond − inside</th></tr>{"".join(rows)}</table>')


# counterfactual rollouts an example file may hold beside `model` (arforcing/evaluation/visual.py)
COUNTERFACTUALS = (("model_mirrored", "mirrored actions"), ("model_zero", "no motion"))

# Steps every rollout figure's slider through its strips; a strip holds frame k at tile
# (k // cols, k % cols), shown through a one-tile window (see arforcing/report/video.py).
SLIDER_JS = """(function(){function setup(f){var s=f.querySelector('input.rollout-slider'),o=f.querySelector('output'),
b=f.querySelector('button.play'),L=JSON.parse(f.getAttribute('data-labels')),t=null;
function show(){var k=+s.value;f.querySelectorAll('img.strip').forEach(function(i){var c=+i.getAttribute('data-cols'),
w=+i.getAttribute('data-w'),h=+i.getAttribute('data-h');i.style.transform='translate('+(-(k%c)*w)+'px,'+(-Math.floor(k/c)*h)+'px)';});
o.textContent=L[k]+' (step '+(k+1)+' of '+L.length+')';}
s.addEventListener('input',show);b.addEventListener('click',function(){if(t){clearInterval(t);t=null;b.textContent='play';return;}
b.textContent='pause';t=setInterval(function(){s.value=(+s.value+1)%L.length;show();},500);});show();}
document.querySelectorAll('figure.rollout-video').forEach(setup);})();"""


def _strip_tile(label: str, frames: np.ndarray, display_hw: tuple[int, int]) -> str:
    strip = frame_strip(frames, display_hw=display_hw)
    (h, w), rows = display_hw, -(-strip.n // strip.cols)
    return (f'<div class="tile"><div class="frame" style="width:{w}px;height:{h}px">'
            f'<img class="strip" alt="{esc(label)}" data-cols="{strip.cols}" data-w="{w}" data-h="{h}" '
            f'width="{strip.cols * w}" height="{rows * h}" src="{data_uri(strip.data, strip.mime)}"></div>'
            f'<div class="tile-label">{esc(label)}</div></div>')


def rollout_figure(uid: str, gt: np.ndarray, rows: Sequence[tuple[str, np.ndarray]], *,
                   context: np.ndarray | None = None, labels: Sequence[str] | None = None) -> str:
    """One example: the context, then ground truth and every row at the step a slider picks.

    Every row has the ground truth's number of frames; each is one frame strip (video.py).
    """
    gt = np.asarray(gt)
    n = len(gt)
    if any(len(f) != n for _, f in rows):
        raise ValueError(f"{uid}: every rollout needs {n} frames like the ground truth, got "
                         f"{[len(f) for _, f in rows]}")
    display_hw = display_size(*gt.shape[1:3])
    h, w = display_hw
    step_labels = [str(labels[k]) if labels is not None and k < len(labels) else f"step {k + 1}" for k in range(n)]
    ctx = ""
    if context is not None and len(context):
        strip = frame_strip(context, display_hw=display_hw, max_cols=len(context))
        ctx = (f'<div class="tile"><img class="context-strip" alt="context frames" width="{len(context) * w}" '
               f'height="{h}" src="{data_uri(strip.data, strip.mime)}"><div class="tile-label">context '
               f'({len(context)} frames)</div></div>')
    tiles = "".join(_strip_tile(label, frames, display_hw) for label, frames in (("ground truth", gt), *rows))
    return (f'<figure class="rollout-video" data-labels="{esc(json.dumps(step_labels))}">{ctx}'
            f'<div class="tiles">{tiles}</div><div class="scrub">'
            f'<input type="range" class="rollout-slider" min="0" max="{n - 1}" value="0" step="1" '
            f'aria-label="rollout step of {esc(uid)}"><output>{esc(step_labels[0])} (step 1 of {n})</output>'
            f'<button type="button" class="play">play</button></div>'
            f'<figcaption>{esc(uid)}: every rollout at the same step; drag the slider or use the arrow keys</figcaption>'
            f'</figure>')


def _video_block(key: str, runs: Sequence[tuple[RunData, dict]], max_videos: int) -> str:
    """Ground truth, then each run's prediction (and its counterfactual rollouts when the example has
    them), for the example observations the first run kept."""
    first_run, first = runs[0]
    figures = []
    for rel in first.get("examples", [])[:max_videos]:
        gt, rows, context, labels, uid = None, [], None, None, rel
        for run, data in runs:
            path = run.root() / rel
            if rel not in data.get("examples", []) or not path.is_file():
                continue
            with np.load(path, allow_pickle=False) as z:
                if gt is None:
                    gt, context, labels, uid = z["gt"], z["context"], [str(s) for s in z["labels"]], str(z["uid"])
                name = run.label if len(runs) > 1 else "model"
                if len(z["model"]) == len(gt):
                    rows.append((name, z["model"]))
                for field, what in COUNTERFACTUALS:
                    if field in z.files and len(z[field]) == len(gt):
                        rows.append((f"{name}: {what}", z[field]))
        if gt is None or not rows:
            continue
        figures.append(rollout_figure(uid, gt, rows, context=context, labels=labels))
    if not figures:
        return ""
    return (f'<h3 id="{esc(key)}-videos">Predictions side by side</h3><p class="note">context frames, then the '
            f'ground truth and each prediction at the step the slider picks ("mirrored actions": the same model from '
            f'the same context and noise with left and right swapped; "no motion": with zero motion).</p>'
            f'{"".join(figures)}')


def visual_section(key: str, runs: Sequence[tuple[RunData, dict]], max_videos: int = 4,
                   pairs: Sequence[tuple[str, str]] | None = None) -> str:
    first = runs[0][1]
    metrics = [m for m in (*DEFAULT_METRICS, *WORLD_METRICS) if any(m in d.get("metrics", {}) for _, d in runs)]
    idx = first.get("index", {})
    intro = (f'<p class="note">split {esc(first["split"])}, {first["n_observations"]} observations '
             f'({esc(idx.get("source", ""))}), {first["goals_per_obs"]} generation(s) per observation, horizons '
             f'{", ".join(f"{h:g}" for h in first["horizons_s"])} s = frames {first["horizon_frames"]} at '
             f'{first["dataset_fps"]} fps, model steps {first["horizon_steps"]}.</p>')
    body = "".join(_metric_block(key, m, runs) for m in metrics)
    return (f'<section class="visual" id="{esc(key)}"><h2>{esc(first["dataset"])} — {esc(first["mode_name"])}</h2>'
            f'{intro}{body}{_comparison_block(key, runs, pairs)}{_drift_block(key, runs)}{_video_block(key, runs, max_videos)}'
            f'</section>')


def _commands_section(runs: Sequence[RunData]) -> str:
    items = []
    for run in runs:
        for key, data in sorted(run.visual.items()):
            items.append((run.label, key, data.get("command"), data.get("config"), data.get("models", {}).get("model")))
        for data in run.planning:
            items.append((run.label, data.get("_file", "planning"), data.get("command"), data.get("config"), None))
    parts = []
    for label, key, command, config, model in items:
        ident = ""
        if model:
            ident = f'<p class="note">checkpoint {esc(model.get("checkpoint"))}, sha256 {esc(model.get("checkpoint_sha256"))}</p>'
        parts.append(f'<h3>{esc(label)}: {esc(key)}</h3>{ident}<pre class="command">{esc(command or "(not recorded)")}</pre>'
                     f'<details><summary>config</summary><pre>{esc(json.dumps(config, indent=1, default=str))}</pre></details>')
    return f'<section id="commands"><h2>Commands and configs</h2>{"".join(parts)}</section>'


def build_report(runs: Sequence[RunData], *, title: str = "arforcing evaluation report", max_videos: int = 4,
                 summary: dict | None = None, pairs: Sequence[tuple[str, str]] | None = None) -> str:
    """The whole page as a string.

    summary: a demo summary.json, rendered first (arforcing.report.summary_section).
    pairs: (label A, label B) run pairs whose paired differences each visual section shows;
        None = every pair (quadratic in the runs: the demo passes each arm vs its seed's reference).
    """

    if not runs:
        raise ValueError("a report needs at least one run")
    labels = [r.label for r in runs]
    for a, b in pairs or ():
        if a not in labels or b not in labels:
            raise ValueError(f"report pair ({a!r}, {b!r}) names a run that is not in the report; runs: {labels}")
    keys = sorted({k for r in runs for k in r.visual})
    sections = [summary_section(summary)] if summary else []
    for key in keys:
        group = [(r, r.visual[key]) for r in runs if key in r.visual]
        sections.append(visual_section(key, group, max_videos, pairs))
    plan = planning_section(runs)

    validation = validation_section(runs)
    images = training_images_section(runs)
    run_rows = "".join(
        f'<tr><td class="label">{esc(r.label)}</td><td class="label">{esc(r.path)}</td>'
        f'<td class="label">{esc(", ".join(sorted(r.visual)) or "–")}</td><td>{len(r.planning)}</td></tr>' for r in runs)
    toc = '<li><a href="#summary">demo summary</a></li>' if summary else ""
    toc += "".join(f'<li><a href="#{esc(k)}">{esc(k)}</a></li>' for k in keys)
    if plan:
        toc += '<li><a href="#planning">planning</a></li>'
    if validation:
        toc += '<li><a href="#validation">validation loss</a></li>'
    if images:
        toc += '<li><a href="#training-images">training image log</a></li>'
    script = f"<script>{SLIDER_JS}</script>" if any('class="rollout-video"' in x for x in sections) else ""
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>'
        f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{CSS}</style></head><body>'
        f'<h1>{esc(title)}</h1><p class="note">generated {esc(time.strftime("%Y-%m-%d %H:%M"))}; every number below '
        f'comes from the JSON files listed, produced by the commands at the end.</p>'
        f'<table class="runs"><tr><th class="label">run</th><th class="label">path</th><th class="label">visual</th>'
        f'<th>planning files</th></tr>{run_rows}</table><ul class="toc">{toc}<li><a href="#commands">commands</a></li></ul>'
        f'{"".join(sections)}{plan}{validation}{images}{_commands_section(runs)}'
        f'{script}</body></html>'
    )


def write_report(run_paths: Sequence[str | Path], out: str | Path, *, labels: Sequence[str] | None = None,
                 title: str | None = None, max_videos: int = 4, summary: str | Path | None = None,
                 pairs: Sequence[tuple[str, str]] | None = None) -> Path:
    """Load the runs (and a demo summary.json), render, write `out` atomically; returns its path."""
    from arforcing.utils.io import atomic_write_text

    if labels is not None and len(labels) != len(run_paths):
        raise ValueError(f"{len(labels)} labels for {len(run_paths)} runs")
    runs = [load_run(p, labels[i] if labels else None) for i, p in enumerate(run_paths)]
    names = [r.label for r in runs]
    if len(set(names)) != len(names):
        raise ValueError(f"run labels must be unique, got {names}; pass --labels")
    summary_data = None
    if summary is not None:
        try:
            summary_data = json.loads(Path(summary).read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{summary}: cannot read the demo summary JSON ({e})") from e
    try:
        page = build_report(runs, title=title or "arforcing evaluation report", max_videos=max_videos,
                            summary=summary_data, pairs=pairs)
    except KeyError as err:  # a nested field the checks in load_run do not cover
        files = ", ".join(str(r.path) for r in runs)
        raise ValueError(f"an evaluation JSON of {files} lacks the field {err} the report needs (a truncated or "
                         "hand-edited file?); re-run `arforcing eval` for it") from err
    atomic_write_text(out, page)
    return Path(out)
