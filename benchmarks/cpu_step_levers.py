"""CPU speed levers for the demo's training step, each on/off against one baseline in one run.

    python benchmarks/cpu_step_levers.py [--json] [--quick] [--configs baseline,compile,...] [--rounds 3]

The step is the base-model recipe (configs/world/recipe.yaml): CDiT-N/4 (0.32 M parameters) on
3x32x32 pixel latents, 4 context frames, x0 parameterization without residual, no learned sigma,
the parallel objective with one target per item (batch 32 = 32 supervised frames per optimizer
step), AdamW lr 2e-3, grad clip 1.0, EMA 0.99, fp32, 1 intra-op thread. Every configuration runs
in a fresh subprocess through the real trainer (`Trainer.setup` / `Trainer.train_step`: objective,
backward, clipping, AdamW, EMA) on in-memory synthetic items (benchmarks/train_throughput.py's).

Configurations (each changes one thing against `baseline`):
- `matmul_1t` / `matmul_2t`: GFLOP/s of a 1024x1024 fp32 matmul at 1 / 2 intra-op threads (the
  rate the step's FLOPs are held against: `of_matmul` = step FLOP/s / the matmul rate at the row's
  thread count);
- `threads2`: 2 intra-op threads; `batch64`: 64 frames per step (compare per frame: `speedup`);
- `channels_last`: the model and the inputs of its patch embedding in channels_last;
- `adamw_foreach`: AdamW(foreach=True); `adamw_fused`: the trainer's `optim.fused=true`;
- `compile`: the trainer's `train.compile=true` (torch.compile, mode default); `compile_s` = first
  step minus a steady step; each compile row gets a fresh, empty inductor cache;
- `compile_autotune`: the same compile in mode "max-autotune-no-cudagraphs" (inductor benchmarks
  kernel choices while compiling; in a try on a loaded 2-core VM it compiled in 108 s).

Per row: ms_per_step (median of the timed steps after warm-up), cpu_ms_per_step (the median's
process-CPU counterpart: the load-independent number on a shared machine), frames_per_s,
speedup = the row's frames/s / baseline's (above 1: the lever pays), step_gflop (matmul, conv and
attention FLOPs of forward + backward, torch.utils.flop_counter, 2 per multiply-add), of_matmul,
and the last step's loss (a sanity check: equal levers train the same). With --rounds R the
non-compile configurations run R times round-robin and each row reports the median round.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RECIPE = HERE.parent / "configs" / "world" / "recipe.yaml"
CONFIGS = ["matmul_1t", "matmul_2t", "baseline", "threads2", "batch64", "channels_last", "adamw_foreach",
           "adamw_fused", "compile", "compile_autotune"]
COMPILED = {"compile", "compile_autotune"}


def matmul_child(threads: int, repeats: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(1024, 1024, generator=g), torch.randn(1024, 1024, generator=g)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return {"gflop_per_s": 2 * 1024**3 / statistics.median(times) / 1e9, "threads": threads}


def step_child(name: str, steps: int, warmup: int) -> dict:
    import torch

    threads = 2 if name == "threads2" else 1
    torch.set_num_threads(threads)
    sys.path.insert(0, str(HERE))
    from train_throughput import SyntheticItems, step_flops

    from arforcing.assemble import build_diffusion, build_model
    from arforcing.config import load_config
    from arforcing.training.distributed import setup_distributed
    from arforcing.training.trainer import Trainer

    batch = 64 if name == "batch64" else 32
    cfg = load_config(RECIPE, [f"train.batch_size={batch}", f"train.num_threads={threads}", "train.device=cpu",
                               "train.precision=fp32", "log.tensorboard=false", "log.progress=false",
                               f"optim.fused={str(name == 'adamw_fused').lower()}",
                               f"train.compile={str(name == 'compile').lower()}"])
    m = cfg.model
    data = SyntheticItems(batch * 4, "parallel", m.context_size, cfg.data.goals_per_obs, m.in_channels, m.input_size)
    model = build_model(cfg)
    if name == "channels_last":
        model = model.to(memory_format=torch.channels_last)
        model.x_embedder.register_forward_pre_hook(
            lambda _mod, args: (args[0].contiguous(memory_format=torch.channels_last), *args[1:]))
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(cfg, model, build_diffusion(cfg), data, out)
        trainer.setup(setup_distributed("none", "cpu"))
        o = cfg.optim
        if name == "adamw_foreach":
            trainer.optimizer = torch.optim.AdamW(trainer.params, lr=o.lr, betas=tuple(o.betas), eps=o.eps,
                                                  weight_decay=o.weight_decay, foreach=True)
        if name == "compile_autotune":
            trainer.wrapped.compile(mode="max-autotune-no-cudagraphs")
        first = None
        for i in range(warmup):
            t0 = time.perf_counter()
            trainer.train_step()
            first = first if first is not None else time.perf_counter() - t0
        wall, cpu, frames, loss = [], [], 0.0, None
        for _ in range(steps):
            t0, c0 = time.perf_counter(), time.process_time()
            metrics = trainer.train_step()
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            frames, loss = metrics["frames"], metrics["loss"]
        flops = step_flops(trainer) if name in ("baseline", "batch64") else None
    ms = 1000 * statistics.median(wall)
    row = {"config": name, "threads": threads, "batch": batch, "frames_per_step": frames, "timed_steps": steps,
           "ms_per_step": ms, "cpu_ms_per_step": 1000 * statistics.median(cpu), "frames_per_s": 1000 * frames / ms,
           "loss": loss, "parameters_m": sum(p.numel() for p in model.parameters()) / 1e6,
           "load_avg": os.getloadavg()[0]}
    if flops is not None:
        row["step_gflop"] = flops / 1e9
    if name in COMPILED:
        row["compile_s"] = first - statistics.median(wall)
    return row


def run_child(name: str, args) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="2" if name in ("threads2", "matmul_2t") else "1")
    with tempfile.TemporaryDirectory() as cache:
        if name in COMPILED:  # an honest compile time: nothing from an earlier run's inductor cache
            env["TORCHINDUCTOR_CACHE_DIR"] = cache
        spec = {"name": name, "steps": args.steps, "warmup": args.warmup}
        proc = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], env=env,
                              capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"configuration {name} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def finish(rows: dict[str, dict]) -> list[dict]:
    """Add speedup (vs baseline), step_gflop (shared by rows of the same batch) and of_matmul."""
    base = rows.get("baseline")
    gflop = {r["batch"]: r["step_gflop"] for r in rows.values() if "step_gflop" in r}
    rate = {r["threads"]: r["gflop_per_s"] for r in rows.values() if "gflop_per_s" in r}
    for row in rows.values():
        if "ms_per_step" not in row:
            continue
        if base is not None:
            row["speedup"] = row["frames_per_s"] / base["frames_per_s"]
            row["cpu_speedup"] = (base["cpu_ms_per_step"] / base["frames_per_step"]) / (
                row["cpu_ms_per_step"] / row["frames_per_step"])
        if row["batch"] in gflop:
            row["step_gflop"] = gflop[row["batch"]]
            achieved = row["step_gflop"] / (row["ms_per_step"] / 1000)
            row["achieved_gflop_per_s"] = achieved
            if row["threads"] in rate:
                row["of_matmul"] = achieved / rate[row["threads"]]
    return list(rows.values())


def print_row(row: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(row), flush=True)
        return
    if "gflop_per_s" in row:
        print(f"{row['config']:18s} 1024^2 matmul {row['gflop_per_s']:7.1f} GFLOP/s at {row['threads']} thread(s)")
        return
    extra = f"  compile {row['compile_s']:.1f} s" if "compile_s" in row else ""
    frac = f"  {row['step_gflop']:.2f} GFLOP, {100 * row['of_matmul']:.0f}% of matmul" if "of_matmul" in row else ""
    print(f"{row['config']:18s} {row['ms_per_step']:8.1f} ms/step (CPU {row['cpu_ms_per_step']:7.1f})  "
          f"{row['frames_per_s']:7.1f} frames/s  x{row.get('speedup', float('nan')):.2f} "
          f"(CPU x{row.get('cpu_speedup', float('nan')):.2f})  loss {row['loss']:.4f}{frac}{extra}", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="one JSON object per configuration on stdout")
    p.add_argument("--quick", action="store_true", help="2 timed steps, 1 warm-up, 1 round (for tests)")
    p.add_argument("--configs", default="", help=f"comma-separated subset of {','.join(CONFIGS)}")
    p.add_argument("--steps", type=int, default=30, help="timed optimizer steps per configuration")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first (a compile row compiles in the first)")
    p.add_argument("--rounds", type=int, default=3, help="round-robin runs of the non-compile configurations")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        spec = json.loads(args.child)
        if spec["name"].startswith("matmul_"):
            row = dict(matmul_child(int(spec["name"][-2]), max(5, spec["steps"])), config=spec["name"])
        else:
            row = step_child(spec["name"], spec["steps"], spec["warmup"])
        print(json.dumps(row))
        return 0
    if args.quick:
        args.steps, args.warmup, args.rounds = 2, 1, 1
    names = [n for n in args.configs.split(",") if n] or CONFIGS
    unknown = sorted(set(names) - set(CONFIGS))
    if unknown:
        p.error(f"unknown configuration(s) {', '.join(unknown)}; expected some of {', '.join(CONFIGS)}")
    if not args.json:
        print(f"torch {__import__('torch').__version__}, {platform.processor() or platform.machine()}, "
              f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}", flush=True)
    runs: dict[str, list[dict]] = {n: [] for n in names}
    for r in range(args.rounds):
        for name in names:
            if r == 0 or name not in COMPILED:
                runs[name].append(run_child(name, args))
    rows = {}
    for name, got in runs.items():
        key = "gflop_per_s" if name.startswith("matmul_") else "ms_per_step"
        got.sort(key=lambda row: row[key])
        rows[name] = dict(got[len(got) // 2], rounds=len(got))
    for row in finish(rows):
        print_row(row, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
