"""One try of the search for a base recipe whose models follow their actions.

Trains the demo's pretraining config with trainer overrides, evaluates its EMA weights in rollout
mode on the training environments (the world's test trajectories, 1 / 2 / 4 s, the demo's sampler,
with the world metrics and the counterfactual-action response), pools them as summary.json does,
and appends one row to OUT/levers.jsonl:

    python experiments/action_levers.py --demo runs/demo --out runs/levers --name share50 \
        data.next_frame_share=0.5
    python experiments/action_levers.py --table runs/levers      # the rows as a markdown table

`--init RUN` forks from a run (init.kind=ours), as the demo's arms do. CPU-seconds of training and
evaluation are recorded beside the numbers (one intra-op thread, as the demo trains).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _train(config: Path, out: Path, overrides: list[str]) -> float:
    from arforcing.cli import main

    start = time.process_time()
    rc = main(["train", "--config", str(config), "--out", str(out), *overrides, "log.progress=false",
               "log.image_every=0"])
    if rc != 0:
        raise SystemExit(f"training {out} failed with exit code {rc}")
    return time.process_time() - start


def _train_envs(demo: Path) -> list[str]:
    manifest = json.loads((demo / "data" / "world" / "manifest.json").read_text())["envs"]
    return [e for e, info in manifest.items() if info["role"] == "train"]


def _evaluate(demo: Path, run: Path, eval_dir: Path, horizons: tuple[float, ...], samples: int,
              guidance: float = 1.0, steps: str = "trailing2") -> list[str]:
    from arforcing.evaluation.visual import VisualEvalConfig, run_visual_eval
    from arforcing.evaluation.world_model import CheckpointPredictor, load_world_model
    from arforcing.metrics import MetricSuite

    train_envs = _train_envs(demo)
    wm = load_world_model(run, which="ema")
    steps = int(steps) if steps.isdigit() else steps
    predictor = CheckpointPredictor(wm, sampler="ddim", steps=steps, checkpoint=run, clip_denoised=True,
                                    action_guidance=guidance)
    suite = MetricSuite(("psnr",), verbose=False)
    for env in train_envs:
        cfg = VisualEvalConfig(root=str(demo / "data"), dataset=env, mode="rollout", fps=4, horizons=horizons,
                               goals_per_obs=1, metrics=("psnr",), sampler="ddim", steps=steps, seed=0,
                               batch_size=16, max_samples=samples, n_boot=1000, video_samples=1,
                               mean_frame_from=tuple(train_envs), world_metrics=str(demo / "world_metrics"))
        run_visual_eval(predictor, cfg, eval_dir, suite=suite, progress=False)
    return train_envs


def _row(name: str, overrides: list[str], summary: dict, train_cpu_s: float, eval_cpu_s: float) -> dict:
    group = summary["action_following"]["groups"]["train_envs"]
    mode = next(iter(group))
    entry = group[mode]["arms"][name]
    resp = entry["response"]
    cmp = summary["vs_baselines"][f"{name}-copy_last"]["train_envs"][mode]

    def cell(r):
        return None if r is None or r.get("mean") is None else \
            [round(r["mean"], 3), round(r["ci_low"], 3) if r.get("ci_low") is not None else None,
             round(r["ci_high"], 3) if r.get("ci_high") is not None else None]

    world = group[mode]["world"]
    return {"name": name, "overrides": overrides, "train_cpu_s": round(train_cpu_s, 1), "eval_cpu_s": round(eval_cpu_s, 1),
            "horizons_s": group[mode]["horizons_s"], "n_turning": resp["n_turning"],
            "mirrored_turning": [cell(r) for r in resp["mirrored"]["response_turning"]],
            "mirrored_all": [cell(r) for r in resp["mirrored"]["response_all"]],
            "zero_all": [cell(r) for r in resp["zero"]["response_all"]],
            "out_diff_mirrored": [cell(r) for r in resp["mirrored"]["output_difference"]],
            "frame_change": [cell(r) for r in resp["frame_change"]],
            "world_mirrored_turning": [cell(r) for r in world["mirrored"]["response_turning"]] if world else None,
            "idm_minus_copy_last": [cell(r) for r in cmp["idm_action_error"]],
            "psnr_minus_copy_last": [cell(r) for r in cmp["psnr"]],
            "gate_passes": entry["gate"]["passes"]}


def _fmt(c) -> str:
    if c is None:
        return "–"
    return f"{c[0]:+.2f} [{c[1]:+.2f}, {c[2]:+.2f}]" if c[1] is not None else f"{c[0]:+.2f}"


def table(out: Path) -> str:
    rows = [json.loads(line) for line in (out / "levers.jsonl").read_text().splitlines() if line.strip()]
    lines = ["| try | overrides | train CPU-s | true − mirrored, turning, 1 / 2 / 4 s (dB) | IDM error − copy-last, "
             "1 / 2 / 4 s | PSNR − copy-last, 1 s | gate |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['name']} | `{' '.join(r['overrides'])}` | {r['train_cpu_s']:.0f} | "
                     f"{' / '.join(_fmt(c) for c in r['mirrored_turning'])} | "
                     f"{' / '.join(_fmt(c) for c in r['idm_minus_copy_last'])} | {_fmt(r['psnr_minus_copy_last'][0])} | "
                     f"{'passes' if r['gate_passes'] else 'fails'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, help="a demo run directory (its world, latents, world metrics, configs)")
    ap.add_argument("--out", type=Path, help="where the tries and levers.jsonl go")
    ap.add_argument("--name", help="this try's name")
    ap.add_argument("--config", default="pretrain_s0", help="the demo's run config to start from (DEMO/configs/NAME.yaml)")
    ap.add_argument("--init", default="", help="fork from this run (init.kind=ours)")
    ap.add_argument("--run", type=Path, help="evaluate this finished run instead of training one")
    ap.add_argument("--samples", type=int, default=12, help="observations per environment")
    ap.add_argument("--guidance", type=float, default=1.0, help="classifier-free guidance scale on the action")
    ap.add_argument("--steps", default="trailing2", help="the sampler's chain (the demo's: trailing2)")
    ap.add_argument("--horizons", default="1,2,4")
    ap.add_argument("--table", type=Path, help="print OUT/levers.jsonl as a markdown table and exit")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    if args.table:
        print(table(args.table))
        return 0
    import torch

    torch.set_num_threads(1)
    overrides = list(args.overrides) + (["init.kind=ours", f"init.path={args.init}"] if args.init else [])
    if args.run:
        run, train_cpu = args.run, 0.0
    else:
        run = args.out / args.name
        train_cpu = _train(args.demo / "configs" / f"{args.config}.yaml", run, overrides)
    start = time.process_time()
    eval_dir = args.out / "eval" / args.name
    _evaluate(args.demo, run, eval_dir, tuple(float(h) for h in args.horizons.split(",")), args.samples,
              args.guidance, args.steps)
    from arforcing.demo.summary import EvalRun, build_summary

    summary = build_summary([EvalRun(args.name, 0, eval_dir)], {"train_envs": _train_envs(args.demo)}, reference=args.name,
                            n_boot=1000)
    row = _row(args.name, overrides + ([f"(eval) action guidance {args.guidance:g}"] if args.guidance != 1 else [])
               + ([f"(eval) DDIM {args.steps}"] if args.steps != "trailing2" else []),
               summary, train_cpu, time.process_time() - start)
    with open(args.out / "levers.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
