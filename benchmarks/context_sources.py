"""How good is each AR Forcing context-update source as a stand-in for the next frame?

    python benchmarks/context_sources.py --run runs/demo/runs/pretrain_s0 --samples 256 --out ctx.json

AR Forcing appends a generated frame x̂ to the context and trains the next step on it; at
inference the context holds the sampler's outputs. This measures, on training windows of the
run's own data (ground-truth context, the next frame x* as target, one generation step), the
frame each source would append:

  x0_same_t    x̂0 of the training forward, t ~ U{0..T-1} (the paper's source, free)
  x0_capped_t  x̂0 at min(t, 150) (the `x0_capped_t` lever)
  x0 at t      x̂0 at fixed t (the curve behind both)
  sampler      the evaluation's own chain (DDIM `--steps`, x0 clipped to [-1, 1]) from fresh noise

Reported per source: MSE to x* and PSNR (8-bit, like the evaluation), and the share of the
last context frame's error that the source removes, `gain = 1 - mse(x̂, x*) / mse(x_last, x*)`
(1 = perfect, 0 = as good as copying the last frame, < 0 = worse than copying). A source whose
gain is far below the sampler's trains the model on contexts that inference never shows it.
Randomness: one fixed generator (`--seed`); the same t and noise for every source that uses them.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from arforcing.evaluation.world_model import load_world_model
from arforcing.metrics.pixel import dequantize, psnr, quantize
from arforcing.rollout import sample_frame, sampling_chain
from arforcing.training.data import build_dataset
from arforcing.utils.io import atomic_write_json

FIXED_T = (0, 50, 150, 250, 500, 750, 999)


def _stats(x: torch.Tensor, target: torch.Tensor, last: torch.Tensor) -> dict:
    mse = ((x - target) ** 2).flatten(1).mean(1)
    copy = ((last - target) ** 2).flatten(1).mean(1)
    return {"mse": mse, "psnr": psnr(dequantize(quantize(x)), dequantize(quantize(target))), "gain": 1 - mse / copy.clamp_min(1e-12)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="training run directory (or model dir) to load")
    p.add_argument("--which", choices=("ema", "model"), default="ema")
    p.add_argument("--data-root", default=None, help="override the run's data.root (run moved)")
    p.add_argument("--latent-cache", default=None, help="override the run's data.latent_cache ('' = none)")
    p.add_argument("--split", default="train")
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", default="trailing2", help="the sampler chain of the `sampler` source (the evaluation's)")
    p.add_argument("--no-clip", action="store_true", help="sampler without clipping x0 to [-1, 1]")
    p.add_argument("--t-cap", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="JSON file to write")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    wm = load_world_model(args.run, which=args.which)
    model, diffusion = wm.model.eval(), wm.diffusion
    cfg = wm.config
    data = replace(cfg.data, split=args.split, min_goal=1, max_goal=1, goals_per_obs=1)
    if args.data_root is not None:
        data = replace(data, root=args.data_root)
    if args.latent_cache is not None:
        data = replace(data, latent_cache=args.latent_cache)
    cfg = replace(cfg, data=data, objective=replace(cfg.objective, name="parallel"))
    dataset = build_dataset(cfg)["dataset"]
    n = min(args.samples, len(dataset))
    if n < 1:
        raise SystemExit(f"{args.run}: the {args.split} split has no training windows")
    indices = np.linspace(0, len(dataset) - 1, n).round().astype(int)
    chain = sampling_chain(diffusion, int(args.steps) if args.steps.isdigit() else args.steps)
    g = torch.Generator().manual_seed(args.seed)
    T = diffusion.num_timesteps
    parts: dict[str, list[dict]] = {}

    def add(name: str, stats: dict) -> None:
        parts.setdefault(name, []).append(stats)

    with torch.no_grad():
        for start in range(0, n, args.batch):
            items = [dataset[int(i)] for i in indices[start : start + args.batch]]
            x_cond = torch.stack([it["x_cond"] for it in items]).float()
            target = torch.stack([it["x_target"][0] for it in items]).float()
            y = torch.stack([it["y"][0] for it in items]).float()
            rel_t = torch.stack([it["rel_t"][0] for it in items]).float()
            last = x_cond[:, -1]
            kwargs = {"cond": model.condition(x_cond, y, rel_t)}
            b = len(items)
            t_rand = torch.randint(0, T, (b,), generator=g)
            noise = torch.randn(target.shape, generator=g)

            def x0_at(t: torch.Tensor) -> torch.Tensor:
                x_t = diffusion.q_sample(target, t, noise=noise)
                return diffusion.p_mean_variance(model, x_t, t, clip_denoised=False, model_kwargs=kwargs)["pred_xstart"]

            add("copy_last", _stats(last, target, last))
            add("x0_same_t", _stats(x0_at(t_rand), target, last))
            add(f"x0_capped_t (t <= {args.t_cap})", _stats(x0_at(t_rand.clamp(max=args.t_cap)), target, last))
            for t in FIXED_T:
                add(f"x0 at t = {t}", _stats(x0_at(torch.full((b,), t)), target, last))
            frame = sample_frame(model, chain, x_cond, y, rel_t, generator=g, clip_denoised=not args.no_clip)
            add(f"sampler ({args.steps}{'' if args.no_clip else ', clipped'})", _stats(frame, target, last))

    rows = {}
    for name, chunks in parts.items():
        cat = {k: torch.cat([c[k] for c in chunks]).double() for k in chunks[0]}
        rows[name] = {k: float(v.mean()) for k, v in cat.items()}
        rows[name]["gain_median"] = float(cat["gain"].median())
    result = {"run": str(args.run), "which": args.which, "split": args.split, "samples": int(n),
              "steps": args.steps, "clip": not args.no_clip, "seed": args.seed, "sources": rows,
              "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])}
    print(f"# {args.run} ({args.which}), {n} {args.split} windows, next frame")
    print(f"{'source':<34} {'mse':>8} {'psnr':>7} {'gain':>7} {'gain med':>8}")
    for name, r in rows.items():
        print(f"{name:<34} {r['mse']:>8.5f} {r['psnr']:>7.2f} {r['gain']:>7.3f} {r['gain_median']:>8.3f}")
    if args.out:
        atomic_write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
