"""Which arm beats both baselines (copy-last, the mean frame) on the metrics that do not reward blur?

    python experiments/variants_table.py OUT.md LABEL=DEMO_DIR [LABEL=DEMO_DIR ...]

Reads each demo run's summary.json and writes one row per (run, arm): on the training environments
pooled (horizons up to 16 s) and on the held-out environment (up to 8 s),
- action error (idm_action_error): the paired difference arm - baseline per horizon, "beats" when
  its 95% CI lies below zero against copy-last AND against the mean frame;
- distribution distance (idm_fd, a set statistic without a CI): "beats" when the arm's distance is
  below both baselines' distances.
The margins are the arm's mean minus the baseline that is harder for it at each horizon (both must be
negative to beat both; for action error the CI decides, see OUT.json); "beats both at" lists the horizons
(s) where the arm beats both, train / held out; the last column says whether it does so at every
horizon of both groups. OUT.json gets the same rows with the numbers and CIs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

GROUPS = {"train_envs": 16.0, "world_heldout": 8.0}  # group -> last horizon the target asks for


def rollout_mode(summary: dict) -> str:
    """The rollout mode's name in summary.json ("rollout_4fps" for the demo's 4 Hz rollouts)."""
    modes = next(iter(summary["visual"].values()))["train_envs"]
    return next(m for m in modes if m.startswith("rollout"))


def _fmt(h: float) -> str:
    return f"{h:g}"


def action_rows(summary: dict, arm: str, group: str) -> dict[float, dict]:
    """{horizon: {base: paired difference row}} of idm_action_error, arm - base."""
    mode = rollout_mode(summary)
    out: dict[float, dict] = {}
    for base in ("copy_last", "mean_frame"):
        rows = summary["vs_baselines"].get(f"{arm}-{base}", {}).get(group, {}).get(mode, {}).get("idm_action_error")
        for r in rows or []:
            out.setdefault(float(r["horizon_s"]), {})[base] = r
    return out


def fd_rows(summary: dict, arm: str, group: str) -> dict[float, dict]:
    """{horizon: {"arm" | base: idm_fd}}."""
    mode = rollout_mode(summary)
    out: dict[float, dict] = {}
    entry = summary["visual"].get(arm, {}).get(group, {}).get(mode, {}).get("idm_fd", {})
    for r in entry.get("per_horizon", []):
        out.setdefault(float(r["horizon_s"]), {})["arm"] = r["mean"]
    for base in ("copy_last", "mean_frame"):
        entry = summary["baselines"].get(base, {}).get(group, {}).get(mode, {}).get("idm_fd", {})
        for r in entry.get("per_horizon", []):
            out.setdefault(float(r["horizon_s"]), {})[base] = r["mean"]
    return out


def arm_row(summary: dict, arm: str) -> dict:
    row: dict = {"arm": arm, "groups": {}}
    every = True
    for group, last in GROUPS.items():
        actions, fds = action_rows(summary, arm, group), fd_rows(summary, arm, group)
        horizons = [h for h in sorted(actions) if h <= last]
        if not horizons:
            every = False
            continue
        act_beats = [h for h in horizons if all(actions[h].get(b, {}).get("ci_high") is not None
                                                 and actions[h][b]["ci_high"] < 0 for b in ("copy_last", "mean_frame"))]
        fd_beats = [h for h in horizons if fds.get(h, {}).get("arm") is not None
                    and all(fds[h]["arm"] < fds[h].get(b, float("-inf")) for b in ("copy_last", "mean_frame"))]
        every = every and len(act_beats) == len(horizons) and len(fd_beats) == len(horizons)
        row["groups"][group] = {
            "horizons_s": horizons, "action_error_beats_both_at": act_beats, "idm_fd_beats_both_at": fd_beats,
            "action_error_minus": {_fmt(h): {b: actions[h].get(b, {}).get("mean") for b in ("copy_last", "mean_frame")}
                                   for h in horizons},
            "idm_fd": {_fmt(h): fds.get(h, {}) for h in horizons},
        }
    row["beats_both_everywhere"] = every
    return row


def main(argv: list[str]) -> None:
    if len(argv) < 2 or any("=" not in a for a in argv[1:]):
        raise SystemExit(__doc__)
    out = Path(argv[0])
    table = []
    for item in argv[1:]:
        label, directory = item.split("=", 1)
        path = Path(directory) / "summary.json"
        if not path.is_file():
            raise SystemExit(f"{path}: no summary.json (has `arforcing demo --out {directory}` finished?)")
        summary = json.loads(path.read_text())
        for arm in summary["visual"]:
            table.append({"run": label, **arm_row(summary, arm)})
    lines = ["| run | arm | action error − the worse-for-the-arm baseline, train 1…16 s / held out 1…8 s | "
             "idm_fd − the closer baseline, train / held out | beats both at | every horizon |",
             "|---|---|---|---|---|---|"]
    for r in table:
        g = r["groups"]

        def cell(key: str) -> str:
            parts = []
            for group in GROUPS:
                hs = g.get(group, {}).get(key)
                parts.append("-" if hs is None else (", ".join(_fmt(h) for h in hs) or "none"))
            return " / ".join(parts)

        def margins(kind: str) -> str:
            parts = []
            for group in GROUPS:
                info = g.get(group)
                if info is None:
                    parts.append("-")
                    continue
                vals = []
                for h in info["horizons_s"]:
                    if kind == "action":
                        v = [x for x in info["action_error_minus"][_fmt(h)].values() if x is not None]
                        vals.append(f"{max(v):+.3f}" if len(v) == 2 else "?")
                    else:
                        fd = info["idm_fd"][_fmt(h)]
                        base = [fd.get(b) for b in ("copy_last", "mean_frame") if fd.get(b) is not None]
                        vals.append(f"{fd['arm'] - min(base):+.1f}" if fd.get("arm") is not None and base else "?")
                parts.append(" ".join(vals))
            return " / ".join(parts)

        beats = f"action {cell('action_error_beats_both_at')}; idm_fd {cell('idm_fd_beats_both_at')}"
        lines.append(f"| {r['run']} | {r['arm']} | {margins('action')} | {margins('fd')} | {beats} | "
                     f"{'yes' if r['beats_both_everywhere'] else 'no'} |")
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(table, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1:])
