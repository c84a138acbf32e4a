"""Speed levers, each measured on and off in one process with interleaved repeats.

    python benchmarks/levers.py [--json] [--levers attention,cem_batch,compile,compile_train,bf16] [--repeats 3]

One JSON line per measurement with --json: `lever`, `what`, `on_s`, `off_s`, `ratio` (on / off,
below 1 = the lever pays) and the settings. Random weights throughout (speed does not depend on
their values); one intra-op thread by default. Wall and process-CPU medians are both reported (`cpu_ratio`: the
load-independent one on a shared machine).

- `attention`: F.scaled_dot_product_attention (on, the default) against the explicit
  softmax(q k^T / sqrt(d)) v (`arforcing.models.layers.attention_backend("math")`), for a CDiT
  forward and one DDIM-10 rollout frame; the outputs' max abs difference is reported.
- `cem_batch`: one CEM decision (120 candidates x 3 repeats x 8 frames, DDIM-10, latent cost) with
  all 360 rollouts in one model batch (on, the default `max_batch=None`) against chunks of 120
  (NWM's planner: one call per repeat) and of 12.
- `compile` / `compile_train`: `arforcing.rollout.compile_for_sampling` (torch.compile) for an
  8-frame rollout at batch 120 (the planner's per-repeat batch), and torch.compile for the Trainer's
  step (the model compiled before the trainer wraps it). Reports the compile time (first call minus a steady call) and the
  steady-state ratio.
- `bf16`: CUDA bf16 autocast for a rollout frame; measured only when CUDA is available, otherwise
  the row says it was not measured.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _time(fn) -> float:
    _sync()
    t0 = time.perf_counter()
    fn()
    _sync()
    return time.perf_counter() - t0


def interleaved(on, off, repeats: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Median (wall, process CPU) seconds of `on` and `off` over alternating rounds, after one
    warm-up call each. On a shared machine the CPU time is the load-independent number."""
    on(), off()
    times = {"on": ([], []), "off": ([], [])}

    def timed(name, fn):
        c0 = time.process_time()
        times[name][0].append(_time(fn))
        times[name][1].append(time.process_time() - c0)

    for r in range(repeats):
        for name, fn in ((("off", off), ("on", on)) if r % 2 else (("on", on), ("off", off))):
            timed(name, fn)
    med = {k: (statistics.median(w), statistics.median(c)) for k, (w, c) in times.items()}
    return med["on"], med["off"]


def row(lever: str, what: str, on: tuple[float, float], off: tuple[float, float], **settings) -> dict:
    return {"lever": lever, "what": what, "on_s": round(on[0], 5), "off_s": round(off[0], 5),
            "ratio": round(on[0] / off[0], 4), "on_cpu_s": round(on[1], 5), "off_cpu_s": round(off[1], 5),
            "cpu_ratio": round(on[1] / off[1], 4), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "machine": platform.processor() or platform.machine(), **settings}


def _model(name: str, latent: int, device: str = "cpu"):
    from arforcing.models import CDiT_models

    model = CDiT_models[name](input_size=latent, context_size=4, in_channels=4,
                              generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for p in model.parameters():  # NWM's init zeroes the output layer; random everywhere instead
            p.normal_(0.0, 0.02)
    return model.to(device).eval()


def _inputs(b: int, latent: int, device: str = "cpu", seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x_cond = torch.randn(b, 4, 4, latent, latent, generator=g).to(device)
    actions = (torch.rand(b, 8, 3, generator=g) * 2 - 1).to(device)
    return x_cond, actions


def attention_rows(args) -> list[dict]:
    from arforcing.diffusion import create_diffusion
    from arforcing.models.layers import attention_backend
    from arforcing.rollout import rollout

    model, latent, b = _model(args.model, args.latent), args.latent, 8
    x_cond, actions = _inputs(b, latent)
    g = torch.Generator().manual_seed(1)
    x, t = torch.randn(b, 4, latent, latent, generator=g), torch.randint(0, 1000, (b,), generator=g)

    def forward(backend):
        with torch.no_grad(), attention_backend(backend):
            return model(x, t, model.condition(x_cond, actions[:, 0], torch.full((b,), 1 / 128)))

    def frame(backend):
        with attention_backend(backend):
            return rollout(model, create_diffusion(""), x_cond, actions[:, :1], 1 / 128, steps=10,
                           generator=torch.Generator().manual_seed(0))

    diff = (forward("sdpa") - forward("math")).abs().max().item()
    settings = dict(model=args.model, latent=[4, latent, latent], batch=b, context=4)
    on, off = interleaved(lambda: forward("sdpa"), lambda: forward("math"), args.repeats)
    out = [row("attention", "CDiT forward, sdpa vs math", on, off, max_abs_diff=diff, **settings)]
    on, off = interleaved(lambda: frame("sdpa"), lambda: frame("math"), args.repeats)
    return out + [row("attention", "one DDIM-10 rollout frame, sdpa vs math", on, off, **settings)]


def cem_rows(args) -> list[dict]:
    from arforcing.diffusion import create_diffusion
    from arforcing.planning.cem import CEMConfig, cem_plan, rollout_predictor
    from arforcing.planning.costs import LatentMSECost
    from arforcing.planning.parameterization import get_parameterization, plan_prior

    model, latent = _model("CDiT-N/2", 8), 8
    predict = rollout_predictor(model, create_diffusion(""), sampler="ddim", steps=10)
    cost, param, prior = LatentMSECost(), get_parameterization("nwm", 8), plan_prior("recon")
    x_cond, _ = _inputs(1, latent)
    goal = torch.randn(1, 4, latent, latent, generator=torch.Generator().manual_seed(3))

    def decision(max_batch):
        return cem_plan(predict, cost, param, x_cond, goal, CEMConfig(120, 5, 3, 1, max_batch),
                        torch.Generator().manual_seed(0), prior)

    same = torch.equal(decision(None).z, decision(120).z)
    out = []
    for chunk in (120, 12):
        on, off = interleaved(lambda: decision(None), lambda c=chunk: decision(c), args.repeats)
        out.append(row("cem_batch", f"one CEM decision: one batch of 360 vs chunks of {chunk}", on, off,
                       model="CDiT-N/2", latent=[4, latent, latent], sampler="ddim-10", candidates=120,
                       repeats=3, frames=8, same_plan_as_chunks_of_120=same))
    return out


def compile_rows(args) -> list[dict]:
    from arforcing.diffusion import create_diffusion
    from arforcing.rollout import compile_for_sampling, rollout

    out = []
    latent, b = args.latent, 120
    eager = _model(args.model, latent)
    compiled = compile_for_sampling(eager)
    x_cond, actions = _inputs(b, latent)
    diffusion = create_diffusion("")

    def roll(model):
        return rollout(model, diffusion, x_cond, actions, 1 / 128, steps=10, generator=torch.Generator().manual_seed(0))

    first = _time(lambda: roll(compiled))
    on, off = interleaved(lambda: roll(compiled), lambda: roll(eager), args.repeats)
    diff = (roll(compiled) - roll(eager)).abs().max().item()
    out.append(row("compile", "8-frame DDIM-10 rollout at batch 120", on, off, compile_s=round(first - on[0], 3),
                   max_abs_diff=diff, model=args.model, latent=[4, latent, latent], batch=b))
    return out


def train_compile_rows(args) -> list[dict]:
    from train_throughput import SyntheticItems

    from arforcing.config import Config
    from arforcing.diffusion import create_diffusion
    from arforcing.training.distributed import setup_distributed
    from arforcing.training.trainer import Trainer

    latent, batch = args.latent, 8
    cfg = Config()
    cfg.model.name, cfg.model.input_size, cfg.model.in_channels = args.model, latent, 4
    cfg.train.batch_size = batch  # Config() trains with parallel supervision
    cfg.log.tensorboard = cfg.log.progress = False
    steps = 2 * (args.repeats + 2)
    trainers = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("on", "off"):
            data = SyntheticItems(batch * steps, "parallel", 4, 4, 4, latent)
            model = _model(args.model, latent).train()
            if name == "on":
                model = torch.compile(model, dynamic=False)
            trainers[name] = Trainer(cfg, model, create_diffusion(""), data, f"{tmp}/{name}")
            trainers[name].setup(setup_distributed("none", "cpu"))
        first = _time(trainers["on"].train_step)
        on, off = interleaved(trainers["on"].train_step, trainers["off"].train_step, args.repeats)
    return [row("compile_train", "Trainer step (parallel, 4 goals)", on, off, compile_s=round(first - on[0], 3),
                model=args.model, latent=[4, latent, latent], batch=batch)]


def bf16_rows(args) -> list[dict]:
    if not torch.cuda.is_available():
        return [{"lever": "bf16", "what": "CUDA bf16 autocast for rollout/planning", "measured": False,
                 "reason": "no CUDA device on this machine"}]
    from arforcing.diffusion import create_diffusion
    from arforcing.rollout import rollout

    model, latent, b = _model(args.model, args.latent, "cuda"), args.latent, 120
    x_cond, actions = _inputs(b, latent, "cuda")

    def frame(bf16):
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            return rollout(model, create_diffusion(""), x_cond, actions[:, :1], 1 / 128, steps=10,
                           generator=torch.Generator("cuda").manual_seed(0)).float()

    diff = (frame(True) - frame(False)).abs().max().item()
    on, off = interleaved(lambda: frame(True), lambda: frame(False), args.repeats)
    return [row("bf16", "one DDIM-10 rollout frame at batch 120, bf16 autocast vs fp32", on, off,
                max_abs_diff=diff, model=args.model, latent=[4, latent, latent], batch=b,
                gpu=torch.cuda.get_device_name())]


LEVERS = {"attention": attention_rows, "cem_batch": cem_rows, "compile": compile_rows,
          "compile_train": train_compile_rows, "bf16": bf16_rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="one JSON line per measurement")
    ap.add_argument("--levers", default=",".join(LEVERS), help=f"comma-separated subset of {','.join(LEVERS)}")
    ap.add_argument("--model", default="CDiT-T/2", help="model of the attention/compile/bf16 rows")
    ap.add_argument("--latent", type=int, default=8, help="latent side of those rows")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.levers.split(",") if n.strip()]
    unknown = sorted(set(names) - set(LEVERS))
    if unknown:
        raise SystemExit(f"--levers: unknown {unknown}; expected some of {', '.join(LEVERS)}")
    for name in names:
        for r in LEVERS[name](args):
            if args.json:
                print(json.dumps(r), flush=True)
            elif "ratio" in r:
                print(f"{r['lever']:9s} {r['what']}: on {r['on_s']:.4f} s, off {r['off_s']:.4f} s, "
                      f"ratio {r['ratio']:.3f} (CPU time {r['cpu_ratio']:.3f})"
                      + (f", compile {r['compile_s']} s" if "compile_s" in r else ""),
                      flush=True)
            else:
                print(f"{r['lever']:9s} {r['what']}: not measured ({r['reason']})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
