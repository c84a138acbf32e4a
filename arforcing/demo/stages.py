"""Resumable stages: each finished stage leaves a validated marker, so a re-run skips it.

A marker `DIR/stages/<name>.json` is written atomically after the stage's work is complete. It
records the digest of the stage's inputs (the profile sections it depends on, upstream results),
the output paths it produced, a small JSON result and the wall time it took. On a re-run a stage
is skipped only if its marker exists, the input digest matches and every recorded output still
exists; otherwise it runs again (and the components' own resumability -- trainer checkpoints,
evaluation shards, latent cache flags -- makes a half-done stage continue where it stopped).

Timing: wall time and process CPU time per stage (on a machine shared with other jobs the CPU
time is the less load-dependent number; with one intra-op thread it is what the stage takes on an
idle core). Progress: every stage prints a header with its budget and an ETA for the whole run, computed
from the remaining stages' budgets scaled by how fast the finished stages ran against theirs.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from arforcing.demo.profiles import section_digest
from arforcing.utils.io import atomic_write_json

MARKER_FORMAT = "arforcing.demo.stage/1"


@dataclass
class StagePlan:
    """A stage to run: its unique name, budget group and wall-time budget share (seconds)."""

    name: str
    group: str
    budget_s: float


@dataclass
class StageRecord:
    name: str
    group: str
    status: str  # "ran" | "skipped"
    elapsed_s: float  # wall time of the run that completed it (recorded in the marker)
    this_run_s: float  # wall time spent in this invocation (0 when skipped)
    budget_s: float
    cpu_s: float  # process CPU time of the run that completed it (all threads; ~wall on an idle core)
    result: dict = field(default_factory=dict)


def _fmt_s(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    return f"{int(seconds // 60)}m{int(seconds % 60):02d}s" if seconds >= 60 else f"{seconds:.0f}s"


class StageRunner:
    """Runs `StagePlan`s in order with markers under `out/stages` (see module docstring)."""

    def __init__(self, out: str | Path, plans: list[StagePlan], *, log: Callable[[str], None] | None = None):
        self.out = Path(out)
        self.dir = self.out / "stages"
        self.plans = {p.name: p for p in plans}
        self.order = [p.name for p in plans]
        if len(self.plans) != len(plans):
            raise ValueError(f"stage names must be unique: {self.order}")
        self.records: dict[str, StageRecord] = {}
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.started = time.perf_counter()

    def marker_path(self, name: str) -> Path:
        return self.dir / f"{name.replace('/', '__')}.json"

    def read_marker(self, name: str, inputs: Any) -> dict | None:
        """The marker of `name` if it is valid for `inputs` (digest) and its outputs exist."""
        path = self.marker_path(name)
        if not path.is_file():
            return None
        try:
            marker = json.loads(path.read_text())
        except json.JSONDecodeError:
            return None  # atomic writes make this unlikely; treat as not done
        if marker.get("format") != MARKER_FORMAT or marker.get("inputs") != section_digest(inputs):
            return None
        if not all((self.out / p).exists() for p in marker.get("outputs", [])):
            return None
        return marker

    def _eta(self, current: str) -> str:
        done = [r for r in self.records.values()]
        spent_budget = sum(r.budget_s for r in done if r.status == "ran")
        spent = sum(r.this_run_s for r in done if r.status == "ran")
        speed = spent / spent_budget if spent_budget > 0 and spent > 0 else 1.0
        idx = self.order.index(current)
        remaining = sum(self.plans[n].budget_s for n in self.order[idx:] if n not in self.records)
        return _fmt_s(remaining * speed)

    def run(self, name: str, inputs: Any, fn: Callable[[], tuple[dict, list[str | Path]]]) -> dict:
        """Run stage `name` unless a valid marker exists; `fn() -> (result, outputs)`; returns result.

        `inputs`: JSON-able value that determines the stage's outputs (its digest is checked).
        `outputs`: paths (absolute or relative to the run directory) that must exist afterwards.
        """
        plan = self.plans[name]
        k = self.order.index(name) + 1
        marker = self.read_marker(name, inputs)
        if marker is not None:
            self.records[name] = StageRecord(name, plan.group, "skipped", float(marker["elapsed_s"]), 0.0,
                                             plan.budget_s, float(marker.get("cpu_s", 0.0)), marker.get("result", {}))
            self.log(f"[{k}/{len(self.order)}] {name}: done already ({_fmt_s(marker['elapsed_s'])} when it ran); skipped")
            return marker.get("result", {})
        self.log(f"[{k}/{len(self.order)}] {name}: running (budget {_fmt_s(plan.budget_s)}; "
                 f"ETA for the rest of the demo {self._eta(name)})")
        t0, c0 = time.perf_counter(), time.process_time()
        result, outputs = fn()
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        rel = []
        base = self.out.resolve()
        for p in outputs:
            p = Path(p)
            if not p.exists():
                raise RuntimeError(f"stage {name} finished but its output {p} does not exist")
            # stored relative to the run directory (read back as out / path): outputs come as paths
            # under a possibly cwd-relative `out`, so both sides are resolved first
            full = p.resolve()
            rel.append(str(full.relative_to(base)) if full.is_relative_to(base) else str(full))
        atomic_write_json(self.marker_path(name), {
            "format": MARKER_FORMAT, "name": name, "group": plan.group, "inputs": section_digest(inputs),
            "outputs": rel, "result": result, "elapsed_s": round(elapsed, 3), "cpu_s": round(cpu, 3),
            "budget_s": plan.budget_s,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        })
        self.records[name] = StageRecord(name, plan.group, "ran", elapsed, elapsed, plan.budget_s, cpu, result)
        over = f"; OVER its budget of {_fmt_s(plan.budget_s)}" if elapsed > 1.25 * plan.budget_s + 5 else ""
        self.log(f"[{k}/{len(self.order)}] {name}: finished in {_fmt_s(elapsed)} (CPU {_fmt_s(cpu)}){over}")
        return result

    def timing(self) -> dict:
        """Per stage and per budget group: measured vs budget seconds (for summary.json)."""
        stages = {n: {"group": r.group, "status": r.status, "elapsed_s": round(r.elapsed_s, 2),
                      "cpu_s": round(r.cpu_s, 2), "this_run_s": round(r.this_run_s, 2), "budget_s": r.budget_s}
                  for n, r in self.records.items()}
        groups: dict[str, dict] = {}
        for r in self.records.values():
            g = groups.setdefault(r.group, {"elapsed_s": 0.0, "cpu_s": 0.0, "budget_s": 0.0})
            g["elapsed_s"] = round(g["elapsed_s"] + r.elapsed_s, 2)
            g["cpu_s"] = round(g["cpu_s"] + r.cpu_s, 2)
            g["budget_s"] = round(g["budget_s"] + r.budget_s, 2)
        total = sum(r.elapsed_s for r in self.records.values())
        return {"stages": stages, "groups": groups, "total_elapsed_s": round(total, 2),
                "total_cpu_s": round(sum(r.cpu_s for r in self.records.values()), 2),
                "total_budget_s": round(sum(p.budget_s for p in self.plans.values()), 2),
                "this_invocation_s": round(time.perf_counter() - self.started, 2)}
