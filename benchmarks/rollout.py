"""Rollout throughput: frames per second of a 16-frame autoregressive rollout with a small CDiT.

    python benchmarks/rollout.py            # table
    python benchmarks/rollout.py --json     # one JSON object per configuration

Configurations: sampler DDPM-250, DDIM-25, DDIM-10 x batch 1 and 120 (120 = the planning
candidates NWM rolls out at once). Each reports frames/s (batch x frames / wall time), the
share of the wall time spent inside the model (forward + `condition`) and how many
frames were timed: runs above `--max-sample-forwards` (batch x steps x frames) time fewer frames
than 16 so the default run stays within a few minutes on a 2-core CPU; every frame costs the
same, so frames/s is unaffected apart from noise.

Default model: CDiT-N/2 (depth 2, width 64) on 4x8x8 latents with 4 context frames, random
weights (speed does not depend on the values). `--model CDiT-T/2` etc. for other sizes.
With CUDA available it also measures CDiT-XL/2 (4 context frames, 4x28x28) forward throughput
in bf16 autocast and its model FLOP utilisation (346.1 GFLOPs per forward per frame, from
tests/fixtures/nwm_cdit_sizes.json).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import torch

from arforcing.diffusion import create_diffusion
from arforcing.models import CDiT_models
from arforcing.rollout import rollout

CONFIGS = [("ddpm", 250), ("ddim", 25), ("ddim", 10)]
XL_GFLOPS_PER_FORWARD = 346.1
# Dense bf16 tensor-core peaks (no sparsity), by device-name substring, first match wins.
BF16_PEAK_TFLOPS = [("H100 PCIe", 756.0), ("H100", 989.0), ("H200", 989.0), ("A100", 312.0), ("L40S", 362.0)]


class TimedModel:
    """Wraps a model and accumulates the wall time spent in it (`condition` and forward).

    frame_cache off: the conditioning is rebuilt at every denoising step (the cost of a forward
    that embeds the context, action and rel_t itself) instead of once per frame.
    On CUDA it synchronises around every call so the times are real; this costs a little
    throughput, so the frames/s of a run with timing on is a lower bound.
    """

    def __init__(self, model: torch.nn.Module, sync: bool, frame_cache: bool = True):
        self.model, self.sync, self.seconds, self.frame_cache = model, sync, 0.0, frame_cache

    def _timed(self, fn, *args, **kwargs):
        if self.sync:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        if self.sync:
            torch.cuda.synchronize()
        self.seconds += time.perf_counter() - t0
        return out

    def condition(self, *args, **kwargs):
        if self.frame_cache:
            return self._timed(self.model.condition, *args, **kwargs)
        return args, kwargs  # embedded by every forward

    def forward(self, x, t, cond):
        if not self.frame_cache:
            args, kwargs = cond
            cond = self._timed(self.model.condition, *args, **kwargs)
        return self._timed(self.model, x, t, cond)

    __call__ = forward


def bench_rollout(model, diffusion, *, sampler, steps, batch, frames, context, latent, device, seed=0,
                  frame_cache: bool = True) -> dict:
    c, h, w = latent
    g = torch.Generator().manual_seed(seed)
    x_cond = torch.randn(batch, context, c, h, w, generator=g).to(device)
    actions = (torch.rand(batch, frames, 3, generator=g) * 2 - 1).to(device)
    timed = TimedModel(model, sync=device.type == "cuda", frame_cache=frame_cache)
    # Warm-up: one frame on a 2-step chain (allocations, kernel selection).
    rollout(model, diffusion, x_cond, actions[:, :1], 1 / 128, sampler=sampler, steps=2, generator=g)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    rollout(timed, diffusion, x_cond, actions, 1 / 128, sampler=sampler, steps=steps,
            generator=torch.Generator().manual_seed(seed), return_all=False)
    if device.type == "cuda":
        torch.cuda.synchronize()
    wall = time.perf_counter() - t0
    return {
        "sampler": sampler,
        "steps": steps,
        "frame_cache": frame_cache,
        "batch": batch,
        "frames_per_s": batch * frames / wall,
        "timed_frames": frames,
        "seconds": wall,
        "model_share": timed.seconds / wall,
        "ms_per_denoising_step": 1000 * wall / (frames * steps),
    }


def bench_xl_cuda(batch: int, iters: int) -> dict:
    """CDiT-XL/2 forward throughput under bf16 autocast and its MFU."""
    device = torch.device("cuda")
    model = CDiT_models["CDiT-XL/2"](context_size=4, input_size=28, in_channels=4).to(device).eval()
    x = torch.randn(batch, 4, 28, 28, device=device)
    x_cond = torch.randn(batch, 4, 4, 28, 28, device=device)
    t = torch.randint(0, 1000, (batch,), device=device)
    y = torch.rand(batch, 3, device=device)
    rel_t = torch.full((batch,), 1 / 128, device=device)
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
        for _ in range(3):
            model(x, t, model.condition(x_cond, y, rel_t))
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(iters):
            model(x, t, model.condition(x_cond, y, rel_t))
        torch.cuda.synchronize()
    wall = time.perf_counter() - t0
    per_s = batch * iters / wall
    achieved = per_s * XL_GFLOPS_PER_FORWARD / 1000.0
    name = torch.cuda.get_device_name(device)
    peak = next((p for key, p in BF16_PEAK_TFLOPS if key in name), None)
    return {
        "sampler": "forward-only", "steps": 1, "batch": batch, "frames_per_s": per_s,
        "model": "CDiT-XL/2", "dtype": "bf16-autocast", "device": name,
        "achieved_tflops": achieved, "peak_bf16_tflops": peak,
        "mfu": achieved / peak if peak else None,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="one JSON object per configuration")
    parser.add_argument("--model", default="CDiT-N/2", help="CDiT registry name (default CDiT-N/2)")
    parser.add_argument("--latent", default="4x8x8", help="latent C x H x W (square), default 4x8x8")
    parser.add_argument("--context", type=int, default=4, help="context frames (NWM: 4)")
    parser.add_argument("--frames", type=int, default=16, help="rollout length")
    parser.add_argument("--batches", default="1,120", help="comma list of batch sizes")
    parser.add_argument("--max-sample-forwards", type=int, default=120_000,
                        help="cap on batch x steps x frames per configuration (fewer frames are timed above it)")
    parser.add_argument("--device", default="cpu", help="device for the small-model rollouts")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--xl-batch", type=int, default=32, help="CDiT-XL/2 forward batch on CUDA")
    parser.add_argument("--frame-cache", choices=("on", "off", "both"), default="on",
                        help="build the conditioning (context tokens, action and rel_t embeddings) once per "
                             "frame (on), at every denoising step (off), or time both side by side and print "
                             "the speed-up")
    args = parser.parse_args(argv)
    caches = {"on": (True,), "off": (False,), "both": (False, True)}[args.frame_cache]

    torch.set_num_threads(args.threads)
    c, h, w = (int(v) for v in args.latent.lower().split("x"))
    if h != w:
        raise SystemExit(f"--latent {args.latent}: CDiT latents are square")
    device = torch.device(args.device)
    model = CDiT_models[args.model](input_size=h, context_size=args.context, in_channels=c,
                                    generator=torch.Generator().manual_seed(0)).to(device).eval()
    diffusion = create_diffusion("")
    header = {"model": args.model, "latent": [c, h, w], "context": args.context, "device": str(device),
              "threads": torch.get_num_threads(), "torch": torch.__version__, "machine": platform.machine()}
    if not args.json:
        print(f"# {header}")
        print(f"{'sampler':>8} {'steps':>5} {'batch':>5} {'cache':>5} {'frames/s':>10} {'model%':>7} {'frames':>6} "
              f"{'ms/step':>8}")
    for batch in (int(b) for b in args.batches.split(",")):
        for sampler, steps in CONFIGS:
            frames = max(1, min(args.frames, args.max_sample_forwards // (batch * steps)))
            fps = {}
            for cache in caches:
                r = bench_rollout(model, diffusion, sampler=sampler, steps=steps, batch=batch, frames=frames,
                                  context=args.context, latent=(c, h, w), device=device, frame_cache=cache)
                r.update(header, rollout_frames=args.frames)
                fps[cache] = r["frames_per_s"]
                if len(caches) == 2 and cache:
                    r["speedup_vs_no_frame_cache"] = fps[True] / fps[False]
                if args.json:
                    print(json.dumps(r), flush=True)
                else:
                    extra = f"  x{r['speedup_vs_no_frame_cache']:.3f}" if "speedup_vs_no_frame_cache" in r else ""
                    print(f"{sampler:>8} {steps:>5} {batch:>5} {'on' if cache else 'off':>5} {r['frames_per_s']:>10.2f} "
                          f"{100 * r['model_share']:>6.1f}% {frames:>6} {r['ms_per_denoising_step']:>8.2f}{extra}",
                          flush=True)
    if torch.cuda.is_available():
        r = bench_xl_cuda(args.xl_batch, iters=10)
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "n/a (unknown peak)"
            print(f"CDiT-XL/2 bf16 forward on {r['device']}: {r['frames_per_s']:.1f} frames/s at batch "
                  f"{r['batch']}, {r['achieved_tflops']:.1f} TFLOP/s, MFU {mfu}")
    else:
        print("CUDA is unavailable: CDiT-XL/2 bf16 throughput / MFU not measured.",
              file=sys.stderr if args.json else sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
