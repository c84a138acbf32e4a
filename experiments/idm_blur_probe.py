"""How much blur the world-trained inverse-dynamics model tolerates: the true frames, blurred.

The action-following gate asks the action error of consecutive generated frames to be below
copy-last's. A model whose frames at 4 s are blurred but move exactly like the truth would score what
the *blurred truth* scores. So this probe takes consecutive true frame pairs of the world's test
trajectories (the training environments, at the evaluation's 4 fps stride), blurs both frames with a
Gaussian of standard deviation sigma (pixels at the metric's resolution), and reports per sigma:

  - PSNR(blurred, true) of the frames (to place a model's PSNR at a horizon on this axis);
  - the IDM action error of the blurred pair, and of the still pair (the frame twice: what a copy-last
    rollout shows), both against the true action, and their paired difference with a bootstrap CI.

Where "blurred pair - still pair" reaches 0, no model with that PSNR can pass the criterion by moving
right: the instrument, not the model, decides. Command (a demo directory's world and world metrics):

    python experiments/idm_blur_probe.py --demo runs/demo --out runs/idm_blur_probe.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, 3, S, S) images blurred by a separable Gaussian of std `sigma` px (edge padding)."""
    if sigma <= 0:
        return x
    radius = max(1, int(np.ceil(3 * sigma)))
    k = torch.exp(-0.5 * (torch.arange(-radius, radius + 1, dtype=x.dtype) / sigma) ** 2)
    k = (k / k.sum()).to(x.dtype)
    c = x.shape[1]
    x = torch.nn.functional.pad(x, (radius, radius, radius, radius), mode="replicate")
    x = torch.nn.functional.conv2d(x, k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return torch.nn.functional.conv2d(x, k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


def psnr(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Per image PSNR (dB) of images in [-1, 1] (peak-to-peak 2)."""
    mse = ((a - b) ** 2).flatten(1).mean(dim=1).clamp_min(1e-12)
    return (10 * torch.log10(4.0 / mse)).numpy()


def bootstrap(values: np.ndarray, n_boot: int = 2000, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(n_boot, len(values)))].mean(axis=1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return {"mean": float(values.mean()), "ci_low": float(lo), "ci_high": float(hi), "n": int(len(values))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, required=True, help="a demo run directory (its data/ and world_metrics/)")
    ap.add_argument("--out", type=Path, required=True, help="the JSON written")
    ap.add_argument("--sigmas", default="0,0.5,0.75,1,1.5,2,3", help="blur standard deviations, pixels")
    ap.add_argument("--max-pairs", type=int, default=2000)
    args = ap.parse_args(argv)
    from arforcing.metrics.inverse_dynamics import build_pairs
    from arforcing.metrics.world_metrics import _training_trajectories, load_world_metrics
    from arforcing.metrics.pixel import dequantize

    torch.set_num_threads(1)
    wm = load_world_metrics(args.demo / "world_metrics")
    root = args.demo / "data"
    trajs = _training_trajectories(root, wm.datasets, split="test")
    pairs = build_pairs(trajs, wm.image_size, wm.stride, args.max_pairs)
    prev, cur = dequantize(pairs.frames[pairs.first]), dequantize(pairs.frames[pairs.second])
    true = pairs.actions.double().numpy()
    std = wm.action_std.numpy()

    def error(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
        return (np.abs(wm.predict_actions(a, b) - true) / std).mean(axis=1)

    rows = []
    for sigma in (float(s) for s in args.sigmas.split(",")):
        bp, bc = gaussian_blur(prev, sigma).clamp(-1, 1), gaussian_blur(cur, sigma).clamp(-1, 1)
        moving, still = error(bp, bc), error(bc, bc)
        rows.append({"sigma_px": sigma, "psnr_db": bootstrap(psnr(bc, cur)), "action_error_pair": bootstrap(moving),
                     "action_error_still": bootstrap(still), "pair_minus_still": bootstrap(moving - still)})
        r = rows[-1]
        print(f"sigma {sigma:4.2f}px  PSNR {r['psnr_db']['mean']:5.2f} dB  IDM error pair {r['action_error_pair']['mean']:.3f}"
              f"  still {r['action_error_still']['mean']:.3f}  pair - still {r['pair_minus_still']['mean']:+.3f} "
              f"[{r['pair_minus_still']['ci_low']:+.3f}, {r['pair_minus_still']['ci_high']:+.3f}]")
    out = {"world_metrics": str(args.demo / "world_metrics"), "datasets": list(wm.datasets), "split": "test",
           "stride": wm.stride, "image_size": wm.image_size, "n_pairs": len(pairs), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
