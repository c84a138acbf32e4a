"""Training cost of the navigation-policy sizes: CPU seconds per optimizer step, side by side.

    .venv/bin/python benchmarks/policy_steps.py [--sizes gnm-cpu,nomad-cpu] [--batch 16,32] [--threads 1]
                                                [--device auto|cpu|cuda]

Times one optimizer step (the training loss of `arforcing.policies.train.policy_loss`, backward,
AdamW) of each size on a random batch at the size's frame resolution, after 2 warm-up steps, and
prints the median process-CPU and wall seconds per step and the steps that fit 10 CPU-minutes.
Data loading is not included (the trainer's frame cache makes it small after the first epoch).
On CUDA (`--device auto` picks it when present) the wall time per step is the number to read.
`--set size:field=value` times a variant of a size (e.g. `nomad-cpu:first_stage_stride=1`).
"""

from __future__ import annotations

import argparse
import ast
import statistics
import time

import torch

from arforcing.policies.registry import build_policy, count_parameters, get_policy_config
from arforcing.policies.train import policy_loss
from arforcing.policies.train_config import PUBLISHED_LOSS


def random_batch(config, b: int, g: torch.Generator, device: str = "cpu") -> dict:
    n, h, w = config.context_size + 1, config.image_height, config.image_width
    width = 2 if config.kind == "nomad" else 4
    batch = {"obs": torch.rand(b, 3 * n, h, w, generator=g) * 2 - 1, "goal": torch.rand(b, 3, h, w, generator=g) * 2 - 1,
             "distance": torch.randint(0, 21, (b,), generator=g).float(), "action_mask": torch.ones(b),
             "actions": torch.rand(b, config.len_traj_pred, width, generator=g) * 2 - 1}
    return {k: v.to(device) for k, v in batch.items()}


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_steps(config, b: int, steps: int, device: str = "cpu") -> tuple[float, float]:
    """(median process-CPU s, median wall s) per optimizer step after 2 warm-up steps."""
    model = build_policy(config, seed=0).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    noise = torch.Generator(device=device).manual_seed(1)  # the loss's draws (goal mask, noise, t)
    alpha = PUBLISHED_LOSS[config.kind][0]
    cpus, walls = [], []
    for k in range(steps + 2):
        batch = random_batch(config, b, g, device)
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        opt.zero_grad(set_to_none=True)
        policy_loss(model, batch, config, alpha, 0.5, noise)["loss"].backward()
        opt.step()
        _sync(device)
        if k >= 2:
            cpus.append(time.process_time() - c0)
            walls.append(time.perf_counter() - t0)
    return statistics.median(cpus), statistics.median(walls)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="gnm-cpu,nomad-cpu")
    ap.add_argument("--batch", default="16,32")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="auto", help="auto (cuda when available) | cpu | cuda")
    ap.add_argument("--set", action="append", default=[], metavar="SIZE:FIELD=VALUE",
                    help="also time SIZE with FIELD replaced (value parsed as a Python literal)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    variants = [(name, {}) for name in args.sizes.split(",")]
    for text in args.set:
        size, assignment = text.split(":", 1)
        field, value = assignment.split("=", 1)
        variants.append((size, {field: ast.literal_eval(value)}))
    print(f"device {device}")
    print(f"{'size':<14} {'variant':<26} {'params':>10} {'batch':>5} {'CPU-s/step':>10} {'wall-s':>7} "
          f"{'steps/10 CPU-min':>16}")
    for size, fields in variants:
        config = get_policy_config(size, **fields)
        params = count_parameters(build_policy(config))
        for b in (int(x) for x in args.batch.split(",")):
            cpu, wall = time_steps(config, b, args.steps, device)
            label = ",".join(f"{k}={v}" for k, v in fields.items()) or "-"
            print(f"{size:<14} {label:<26} {params:>10,} {b:>5} {cpu:>10.3f} {wall:>7.3f} {600 / cpu:>16,.0f}",
                  flush=True)


if __name__ == "__main__":
    main()
