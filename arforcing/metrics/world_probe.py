"""Check a world's metric models on predictions whose quality is known in advance.

On a split's real trajectories it scores, per horizon, four "predictions" of the future frames:
- `true_future`: the real frames (a set distance of 0 by construction: the reference);
- `blurred`: the real frames blurred (Gaussian, `blur_sigma` pixels at the evaluation resolution);
- `mean_frame`: the mean training frame (`pooled_mean_frame` of the metric models' datasets);
- `copy_last`: the last context frame;
- `other_future`: the real future of another observation: real frames, and as a set exactly the
  true one, but not this context's future. Only `idm_fd_ctx` and the action error can see it.
A metric that does not reward blur ranks `true_future` first on every horizon; PSNR, reported
next to them, does not. `arforcing metrics probe` prints the table (docs/evaluation.md).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from arforcing.data.actions import step_actions
from arforcing.data.format import DatasetPaths, load_trajectory, read_split
from arforcing.data.images import load_frames
from arforcing.data.mean_frame import pooled_mean_frame
from arforcing.data.registry import get_dataset
from arforcing.metrics.pixel import dequantize, psnr, quantize
from arforcing.metrics.world_metrics import ACTION_ERROR, SET_METRICS, WorldMetrics, set_distances

STREAMS = ("true_future", "blurred", "mean_frame", "copy_last", "other_future")


def blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian blur of `(N, 3, S, S)` images, kernel 2*ceil(3 sigma)+1 pixels."""
    from torchvision.transforms.functional import gaussian_blur

    k = 2 * math.ceil(3 * sigma) + 1
    return gaussian_blur(images, [k, k], [sigma, sigma])


def _q(images: torch.Tensor) -> torch.Tensor:
    """8-bit levels, as the evaluation scores every frame."""
    return dequantize(quantize(images))


def _observations(root, dataset: str, split: str, n_steps: int, stride: int, every: int, max_obs: int | None,
                  splits_dir=None) -> list[tuple]:
    paths = DatasetPaths(root, dataset, splits_dir)
    split_file = paths.split_file(split)
    if not split_file.is_file():
        raise FileNotFoundError(f"{split_file}: the {split} split of dataset {dataset!r} does not exist")
    obs = []
    for name in read_split(split_file):
        traj = load_trajectory(paths.traj_dir(name))
        obs += [(traj, c) for c in range(0, traj.n_frames - n_steps * stride, every)]
    if not obs:
        raise ValueError(f"{split_file}: no trajectory of the {split} split has {n_steps * stride + 1} frames "
                         f"(the longest horizon, {n_steps} steps of {stride} frames)")
    if max_obs is not None and len(obs) > max_obs:
        obs = [obs[k] for k in np.unique(np.linspace(0, len(obs) - 1, max_obs).round().astype(np.int64))]
    return obs


def probe_world_metrics(wm: WorldMetrics, root, dataset: str, steps: Sequence[int] = (1, 2, 4, 8, 16), *,
                        split: str = "test", every: int = 4, max_obs: int | None = 200, blur_sigma: float = 1.0,
                        mean_frame: torch.Tensor | None = None, splits_dir=None) -> dict:
    """{"streams": {stream: {metric: [value per step]}}, ...} on real observations of `dataset`'s split.

    `steps` are rollout steps of `wm.stride` frames each. Action errors and PSNR are means over the
    observations; the set distances compare each stream's frames with the true frames of the same
    observations, as the visual evaluation does.
    """
    wm.check_world(root, splits_dir)
    spec, s, stride = get_dataset(dataset, root=root), wm.image_size, wm.stride
    steps = sorted(int(k) for k in steps)
    obs = _observations(root, dataset, split, steps[-1], stride, every, max_obs, splits_dir)
    if mean_frame is None:
        mean_frame, _ = pooled_mean_frame([DatasetPaths(root, d, splits_dir) for d in wm.datasets], s)
    offsets = sorted({0, *(k * stride for k in steps), *((k - 1) * stride for k in steps)})
    files = [t.frame_path(c + d) for t, c in obs for d in offsets]
    frames = load_frames(files, s).unflatten(0, (len(obs), len(offsets)))
    frames = _q(frames.flatten(0, 1)).unflatten(0, frames.shape[:2])
    mean_frame = _q(mean_frame[None])[0]
    at = {d: i for i, d in enumerate(offsets)}
    actions = np.stack([step_actions(t.position[c : c + steps[-1] * stride + 1], t.yaw[c : c + steps[-1] * stride + 1],
                                     spec, stride=stride) for t, c in obs])
    last = frames[:, at[0]]
    if len(obs) < 4:
        raise ValueError(f"dataset {dataset!r} {split}: {len(obs)} observations; the probe needs >= 4")
    other = np.roll(np.arange(len(obs)), len(obs) // 2)  # another observation's future, far away in the list
    ctx = wm.features(last)
    out: dict[str, dict[str, list]] = {name: {m: [] for m in ("psnr", ACTION_ERROR, *SET_METRICS)} for name in STREAMS}
    for k in steps:
        cur, prev = frames[:, at[k * stride]], frames[:, at[(k - 1) * stride]]
        still_mean = mean_frame.expand_as(cur)
        preds = {"true_future": (prev, cur), "blurred": (_q(blur(prev, blur_sigma)), _q(blur(cur, blur_sigma))),
                 "mean_frame": (still_mean, still_mean), "copy_last": (last, last),
                 "other_future": (prev[other], cur[other])}
        real = wm.features(cur)
        for name, (p_prev, p_cur) in preds.items():
            out[name]["psnr"].append(float(psnr(p_cur, cur).mean()))
            out[name][ACTION_ERROR].append(float(wm.action_error(p_prev, p_cur, actions[:, k - 1], spec).mean()))
            fake = wm.features(p_cur)
            dist = set_distances(real, ctx, fake, ctx)
            for m in SET_METRICS:
                out[name][m].append(dist[m])
    return {"dataset": dataset, "split": split, "n_observations": len(obs), "steps": steps, "stride": stride,
            "horizons_s": [k * stride / spec.fps for k in steps], "blur_sigma_px": blur_sigma, "image_size": s,
            "world_digest": wm.world_digest, "streams": out}


def format_probe(result: dict) -> str:
    """A plain-text table: one row per metric and stream, one column per horizon."""
    heads = " ".join(f"{h:>8g}s" for h in result["horizons_s"])
    lines = [f"{result['dataset']} {result['split']}: {result['n_observations']} observations, blur sigma "
             f"{result['blur_sigma_px']:g}px at {result['image_size']}px", f"{'metric':14s} {'stream':12s} {heads}"]
    for metric in next(iter(result["streams"].values())):
        for stream, values in result["streams"].items():
            lines.append(f"{metric:14s} {stream:12s} " + " ".join(f"{v:9.4g}" for v in values[metric]))
    return "\n".join(lines)


__all__ = ["STREAMS", "blur", "format_probe", "probe_world_metrics"]
