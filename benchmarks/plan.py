"""Planning throughput: seconds per planning episode and candidate-frames per second.

    python benchmarks/plan.py            # table
    python benchmarks/plan.py --json     # one JSON object per configuration

One planning episode = one decision as in the paper's open-loop evaluation: a CEM iteration over
120 candidates x 3 repeated rollouts of 8 frames (one rollout batch of 360), top-5 refit, plus the
single rollout of the chosen plan (`arforcing.planning.cem.plan_open_loop` with one goal). A
candidate-frame is one predicted frame of one candidate rollout (120 x 3 x 8 = 2880 per
iteration); candidate-frames/s counts those over the whole episode (wall) time. The process CPU
time per episode is printed too: on a shared machine it is the less load-dependent number.

Default model: CDiT-N/2 (depth 2, width 64) with random weights on 4x8x8 latents, 4 context frames
(speed does not depend on the weight values), DDIM with 10 steps (the evaluation default), the
weight-free latent cost. `--lpips-standin` adds LPIPS's compute (AlexNet trunk with random weights,
identical FLOPs to the real cost) on latents decoded to `--image-size` pixels.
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
from arforcing.planning.cem import CEMConfig, plan_open_loop, rollout_predictor
from arforcing.planning.costs import LatentMSECost, LPIPSCost
from arforcing.planning.parameterization import get_parameterization, plan_prior


def _lpips_standin(image_size: int, latent_hw: int) -> LPIPSCost:
    import lpips

    torch.manual_seed(0)
    net = lpips.LPIPS(net="alex", pretrained=True, pnet_rand=True, verbose=False).eval()
    scale = image_size // latent_hw

    def decode(lat: torch.Tensor) -> torch.Tensor:  # 4 -> 3 channels, nearest upsampling: cheap
        return torch.tanh(lat[:, :3]).repeat_interleave(scale, -1).repeat_interleave(scale, -2)

    @torch.no_grad()
    def dist(a, b):
        return net(a, b)

    return LPIPSCost(dist, decode, batch_size=120, source="random-weight AlexNet stand-in")


def bench(args, param_name: str, cost_name: str) -> dict:
    torch.manual_seed(0)
    c, hw = 4, args.latent
    model = CDiT_models[args.model](context_size=4, input_size=hw, in_channels=c).eval()
    predict = rollout_predictor(model, create_diffusion(""), sampler=args.sampler, steps=args.steps)
    cost = LatentMSECost() if cost_name == "latent" else _lpips_standin(args.image_size, hw)
    param = get_parameterization(param_name, 8)
    cem = CEMConfig(args.candidates, args.elites, args.repeats, args.iters)
    g = torch.Generator().manual_seed(0)
    x_cond = torch.randn(1, 4, c, hw, hw, generator=g)
    goal_lat = torch.randn(1, 1, c, hw, hw, generator=g)
    goal = cost.goal_from_latent(goal_lat[:, 0])[:, None]
    prior = plan_prior("recon")
    # warm-up: a tiny plan (allocations)
    plan_open_loop(predict, cost, param, CEMConfig(4, 2, 1, 1), x_cond, goal, prior, g)
    times, cpu = [], []
    for _ in range(args.episodes):
        t0, c0 = time.perf_counter(), time.process_time()
        res = plan_open_loop(predict, cost, param, cem, x_cond, goal, prior, g)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    sec = sum(times) / len(times)
    cand_frames = cem.iters * cem.candidates * cem.repeats * param.horizon
    return {
        "model": args.model, "latent": [c, hw, hw], "param": param_name, "cost": cost_name,
        "sampler": args.sampler, "steps": args.steps, "candidates": cem.candidates, "elites": cem.elites,
        "repeats": cem.repeats, "iters": cem.iters, "horizon": param.horizon, "episodes": args.episodes,
        "seconds_per_episode": round(sec, 3), "cpu_seconds_per_episode": round(sum(cpu) / len(cpu), 3),
        "candidate_frames_per_episode": cand_frames,
        "candidate_frames_per_s": round(cand_frames / sec, 2), "rollout_frames": res.rollout_frames,
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--model", default="CDiT-N/2")
    ap.add_argument("--latent", type=int, default=8, help="latent height/width")
    ap.add_argument("--sampler", default="ddim")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--candidates", type=int, default=120)
    ap.add_argument("--elites", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--iters", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=2, help="timed episodes per configuration (mean reported)")
    ap.add_argument("--lpips-standin", action="store_true", help="also time the LPIPS cost (random AlexNet)")
    ap.add_argument("--image-size", type=int, default=64, help="decoded image size for the LPIPS stand-in")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    configs = [("nwm", "latent"), ("per_step", "latent")] + ([("nwm", "lpips")] if args.lpips_standin else [])
    rows = [bench(args, p, c) for p, c in configs]
    if args.json:
        for r in rows:
            print(json.dumps(r))
    else:
        print("| param | cost | sampler | s / episode | CPU s / episode | candidate-frames / s |")
        print("| --- | --- | --- | --- | --- | --- |")
        for r in rows:
            print(f"| {r['param']} | {r['cost']} | {r['sampler']}-{r['steps']} | {r['seconds_per_episode']} | "
                  f"{r['cpu_seconds_per_episode']} | {r['candidate_frames_per_s']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
