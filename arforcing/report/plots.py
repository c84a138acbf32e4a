"""Static plots for the report (matplotlib, Agg backend, returned as PNG bytes).

Metric plots put the horizon on a log2 axis (the horizons double: 1, 2, 4, 8, 16 s), draw each
model as a line with its 95% CI band, and draw baselines dashed in grey tones so a model that
does not beat them is visible at a glance.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402

_MODEL_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
                 "#bcbd22", "#000080")
_BASELINE_STYLE = {"copy_last": ("#555555", "--", "s"), "mean_frame": ("#999999", ":", "^"),
                   "paper": ("#c98b00", "-.", "x")}


@dataclass
class Series:
    """One line: values per horizon (None = absent at that horizon)."""

    label: str
    horizons: Sequence[float]
    mean: Sequence[float | None]
    ci_low: Sequence[float | None] | None = None
    ci_high: Sequence[float | None] | None = None
    baseline: str | None = None  # baseline key (or "paper") -> dashed grey / ochre style


def _png(fig) -> bytes:
    """The figure as a palette PNG: line plots need few colours, and a 128-colour palette keeps a
    report's dozens of plots small (about a third of the size of the RGBA PNG matplotlib writes)."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", facecolor="white")
    plt.close(fig)
    buf.seek(0)
    img = Image.open(buf).convert("RGB").quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    out = io.BytesIO()
    img.save(out, format="PNG", optimize=True)
    return out.getvalue()


def metric_plot(series: Sequence[Series], ylabel: str, title: str, *, higher_is_better: bool,
                inside_limit_s: float | None = None) -> bytes:
    """Metric vs horizon with CI bands; `inside_limit_s` shades horizons beyond the training length."""
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    color_i = 0
    for s in series:
        pts = [(h, m, lo, hi) for h, m, lo, hi in zip(
            s.horizons, s.mean, s.ci_low or [None] * len(s.mean), s.ci_high or [None] * len(s.mean)) if m is not None]
        if not pts:
            continue
        hs, ms = [p[0] for p in pts], [p[1] for p in pts]
        if s.baseline:
            color, ls, marker = _BASELINE_STYLE.get(s.baseline, ("#777777", "--", "x"))
        else:
            color, ls, marker = _MODEL_COLORS[color_i % len(_MODEL_COLORS)], "-", "o"
            color_i += 1
        ax.plot(hs, ms, ls=ls, marker=marker, color=color, label=s.label, lw=1.8 if not s.baseline else 1.3, ms=4)
        band = [(h, lo, hi) for h, _, lo, hi in pts if lo is not None and hi is not None]
        if band:
            ax.fill_between([b[0] for b in band], [b[1] for b in band], [b[2] for b in band], color=color,
                            alpha=0.15 if not s.baseline else 0.10, lw=0)
    all_h = sorted({h for s in series for h in s.horizons})
    if inside_limit_s is not None and all_h and all_h[-1] > inside_limit_s:
        ax.axvspan(inside_limit_s * 1.05, all_h[-1] * 1.2, color="#f3e3c3", alpha=0.5, lw=0,
                   label="beyond training length")
    if all_h and all_h[0] > 0:
        ax.set_xscale("log", base=2)
        ax.set_xticks(all_h)
        ax.set_xticklabels([f"{h:g}" for h in all_h])
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel(f"{ylabel} ({'higher' if higher_is_better else 'lower'} is better)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _png(fig)


def trajectory_plot(paths: Sequence[tuple[str, Sequence[Sequence[float]]]], title: str,
                    goal: Sequence[float] | None = None) -> bytes:
    """Planned vs ground-truth (x, y) paths in one frame; the first path is drawn as ground truth."""
    fig, ax = plt.subplots(figsize=(3.6, 3.6))
    for i, (label, xy) in enumerate(paths):
        if not xy:
            continue
        xs, ys = [p[0] for p in xy], [p[1] for p in xy]
        style = dict(color="black", lw=2.2, ls="-") if i == 0 else dict(color=_MODEL_COLORS[(i - 1) % 6], lw=1.6, ls="--")
        ax.plot(xs, ys, marker="o", ms=2.5, label=label, **style)
        ax.plot(xs[0], ys[0], marker="s", color=style["color"], ms=5)
    if goal is not None:
        ax.plot(goal[0], goal[1], marker="*", color="gold", mec="black", ms=12, label="goal", ls="none")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _png(fig)


def curve_plot(curves: Sequence[tuple[str, Sequence[tuple[float, float]], str | None]], xlabel: str, ylabel: str,
               title: str) -> bytes:
    """Lines of (x, y) points, e.g. a loss against training steps; `baseline` styles as in metric_plot."""
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    color_i = 0
    for label, points, baseline in curves:
        if not points:
            continue
        if baseline:
            color, ls, marker = _BASELINE_STYLE.get(baseline, ("#777777", "--", "x"))
        else:
            color, ls, marker = _MODEL_COLORS[color_i % len(_MODEL_COLORS)], "-", "o"
            color_i += 1
        ax.plot([p[0] for p in points], [p[1] for p in points], ls=ls, marker=marker, color=color, label=label,
                lw=1.6, ms=3)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _png(fig)
