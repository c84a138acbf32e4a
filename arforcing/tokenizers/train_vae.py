"""Train the small `learned-vae` AutoencoderKL on a world's frames (CPU-sized).

Loss per batch: l1 * |x_hat - x| + mse * (x_hat - x)^2 + edge * |grad x_hat - grad x| (finite
differences, a cheap stand-in for a perceptual term: real LPIPS needs AlexNet weights that are
not available offline) + kl * KL(q(z|x) || N(0, I)), every term a mean per element. The decoder
is trained on posterior samples, so the latent space stays smooth for the diffusion model.

Everything random (initialisation, batch order, flips, posterior noise) comes from `seed`.
After training the latent statistics of the training frames give the scale (1/std) and shift
(mean) stored with the model; held-out frames give the reconstruction PSNR.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from arforcing.tokenizers.learned_vae import LearnedVAEConfig, build_autoencoder


@dataclass
class VAETrainConfig:
    steps: int = 2000
    batch_size: int = 16
    lr: float = 1e-3
    warmup_steps: int = 50
    min_lr_ratio: float = 0.1  # cosine decay down to lr * min_lr_ratio
    weight_decay: float = 0.0
    l1_weight: float = 1.0
    mse_weight: float = 1.0
    edge_weight: float = 0.5  # L1 on image gradients; its effect: benchmarks/RESULTS.md, "`learned-vae`"
    kl_weight: float = 1e-4
    flip: bool = True  # random horizontal flips (mirror worlds are equally plausible frames)
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 100
    stats_frames: int = 2048  # training frames used for the latent mean/std


@dataclass
class VAETrainResult:
    vae: torch.nn.Module
    scale_factor: float
    shift_factor: float
    history: list[dict] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)


def to_float(images_u8: torch.Tensor) -> torch.Tensor:
    """uint8 (N, 3, H, W) -> float32 in [-1, 1] (the image pipeline's arithmetic)."""
    return images_u8.float().div(255).sub(0.5).div(0.5)


def _image_gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]


def _lr_at(step: int, cfg: VAETrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    cosine = 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * cosine)


def vae_loss(vae: torch.nn.Module, x: torch.Tensor, noise: torch.Tensor, cfg: VAETrainConfig) -> dict:
    """Loss terms for one batch x (B, 3, H, W) in [-1, 1]; noise (B, C, h, w) standard normal."""
    dist = vae.encode(x).latent_dist
    z = dist.mean + dist.std * noise
    x_hat = vae.decode(z).sample
    diff = x_hat - x
    terms = {"l1": diff.abs().mean(), "mse": diff.pow(2).mean()}
    if cfg.edge_weight:
        (gx, gy), (hx, hy) = _image_gradients(x), _image_gradients(x_hat)
        terms["edge"] = 0.5 * ((hx - gx).abs().mean() + (hy - gy).abs().mean())
    terms["kl"] = 0.5 * (dist.mean.pow(2) + dist.var - 1.0 - dist.logvar).mean()
    terms["loss"] = (
        cfg.l1_weight * terms["l1"]
        + cfg.mse_weight * terms["mse"]
        + cfg.edge_weight * terms.get("edge", 0.0)
        + cfg.kl_weight * terms["kl"]
    )
    return terms


@torch.no_grad()
def latent_stats(vae: torch.nn.Module, images_u8: torch.Tensor, batch_size: int = 64) -> tuple[float, float]:
    """Mean and std over all elements of the posterior means of `images_u8` (N, 3, H, W)."""
    total, total_sq, count = 0.0, 0.0, 0
    for start in range(0, len(images_u8), batch_size):
        z = vae.encode(to_float(images_u8[start : start + batch_size])).latent_dist.mean.double()
        total += z.sum().item()
        total_sq += z.pow(2).sum().item()
        count += z.numel()
    mean = total / count
    std = math.sqrt(max(total_sq / count - mean * mean, 1e-12))
    return mean, std


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-image PSNR (dB) of images in [-1, 1], computed on the [0, 1] scale: (B,)."""
    mse = ((a.clamp(-1, 1) - b.clamp(-1, 1)) / 2).pow(2).flatten(1).mean(1)
    return 10 * torch.log10(1.0 / mse.clamp_min(1e-10))


@torch.no_grad()
def reconstruction_psnr(vae: torch.nn.Module, images_u8: torch.Tensor, batch_size: int = 64) -> dict:
    """Mean PSNR of mode-encode -> decode, and of the `pixel` baseline with the same latent grid.

    The baseline box-downsamples to the latent's spatial size and upsamples bilinearly: what a
    pixel tokenizer with as many tokens would give.
    """
    vae_psnr, pix_psnr = [], []
    for start in range(0, len(images_u8), batch_size):
        x = to_float(images_u8[start : start + batch_size])
        z = vae.encode(x).latent_dist.mean
        vae_psnr.append(psnr(vae.decode(z).sample, x))
        small = F.interpolate(x, size=z.shape[-2:], mode="area")
        up = F.interpolate(small, size=x.shape[-2:], mode="bilinear", align_corners=False)
        pix_psnr.append(psnr(up, x))
    v, p = torch.cat(vae_psnr), torch.cat(pix_psnr)
    return {
        "psnr": float(v.mean()),
        "psnr_std": float(v.std()) if len(v) > 1 else 0.0,
        "pixel_baseline_psnr": float(p.mean()),
        "n_frames": int(len(v)),
    }


def train_vae(
    train_u8: torch.Tensor,
    model_cfg: LearnedVAEConfig,
    cfg: VAETrainConfig,
    heldout_u8: torch.Tensor | None = None,
    log: Callable[[str], None] = print,
) -> VAETrainResult:
    """Train a VAE on `train_u8` uint8 (N, 3, S, S); evaluate on `heldout_u8` if given."""
    if train_u8.dtype != torch.uint8 or train_u8.ndim != 4 or train_u8.shape[1] != 3:
        raise ValueError(f"training frames must be uint8 (N, 3, S, S), got {train_u8.dtype} {tuple(train_u8.shape)}")
    size = train_u8.shape[-1]
    if size % model_cfg.downsample_factor:
        raise ValueError(f"image size {size} is not divisible by the VAE downsampling {model_cfg.downsample_factor}")
    vae = build_autoencoder(model_cfg, image_size=size, seed=cfg.seed).train()
    opt = torch.optim.AdamW(vae.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    latent_hw = size // model_cfg.downsample_factor
    history: list[dict] = []
    running: dict[str, float] = {}
    t0 = time.perf_counter()
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, cfg)
        idx = torch.randint(len(train_u8), (cfg.batch_size,), generator=gen)
        x = to_float(train_u8[idx])
        if cfg.flip:
            flip = torch.rand(cfg.batch_size, generator=gen) < 0.5
            x = torch.where(flip[:, None, None, None], x.flip(-1), x)
        noise = torch.randn((cfg.batch_size, model_cfg.latent_channels, latent_hw, latent_hw), generator=gen)
        terms = vae_loss(vae, x, noise, cfg)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(vae.parameters(), cfg.grad_clip)
        opt.step()
        for k, v in terms.items():
            running[k] = running.get(k, 0.0) + float(v.detach())
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            n = (step % cfg.log_every) + 1
            row = {"step": step + 1, "time_s": round(time.perf_counter() - t0, 2)}
            row.update({k: v / n for k, v in running.items()})
            history.append(row)
            running = {}
            log(
                f"step {row['step']}/{cfg.steps}  loss {row['loss']:.4f}  l1 {row['l1']:.4f}  "
                f"mse {row['mse']:.5f}  kl {row['kl']:.3f}  ({row['time_s']:.0f} s)"
            )
    train_time = time.perf_counter() - t0
    vae.eval()
    gen_stats = torch.Generator().manual_seed(cfg.seed + 1)
    n_stats = min(cfg.stats_frames, len(train_u8))
    stats_idx = torch.randperm(len(train_u8), generator=gen_stats)[:n_stats]
    shift, std = latent_stats(vae, train_u8[stats_idx])
    metrics = {"train_time_s": round(train_time, 1), "steps": cfg.steps, "latent_mean": shift, "latent_std": std}
    if heldout_u8 is not None and len(heldout_u8):
        metrics["heldout"] = reconstruction_psnr(vae, heldout_u8)
        log(
            f"held-out PSNR {metrics['heldout']['psnr']:.2f} dB on {metrics['heldout']['n_frames']} frames "
            f"(pixel baseline at the same grid: {metrics['heldout']['pixel_baseline_psnr']:.2f} dB)"
        )
    metrics["train_config"] = asdict(cfg)
    return VAETrainResult(vae=vae, scale_factor=1.0 / std, shift_factor=shift, history=history, metrics=metrics)


# --------------------------------------------------------------------------- from a dataset root
def _frame_paths(root: Path, datasets: Sequence[str], splits: Path | None, seed: int, max_frames: int,
                 heldout_frames: int, log: Callable[[str], None]) -> tuple[list, list]:
    """(train, held-out) frame paths of `datasets` under `root`.

    Trajectories come from the train / test split files; a dataset without split files gets a
    seeded 90/10 split of its trajectories, so held-out frames never come from training trajectories.
    """
    from arforcing.data.format import DatasetPaths, load_trajectory, read_split
    from arforcing.data.split import make_splits

    rng = np.random.default_rng(seed)
    train, held = [], []
    for name in datasets:
        paths = DatasetPaths(root, name, splits)
        if paths.split_file("train").is_file():
            train_names = read_split(paths.split_file("train"))
            test_file = paths.split_file("test")
            test_names = read_split(test_file) if test_file.is_file() else []
        else:
            names = [n for n in paths.trajectory_names() if (paths.traj_dir(n) / "traj_data.pkl").is_file()]
            train_names, test_names = make_splits(names, 0.1, seed)
            log(f"{name}: no split files under {paths.splits_dir}; holding out {len(test_names)} of "
                f"{len(names)} trajectories (seed {seed})")
        for names, out in ((train_names, train), (test_names, held)):
            for traj_name in names:
                traj = load_trajectory(paths.traj_dir(traj_name))
                out.extend(traj.frame_path(i) for i in range(traj.n_frames))

    def subset(paths_list: list, limit: int) -> list:
        if len(paths_list) <= limit:
            return paths_list
        keep = np.sort(rng.choice(len(paths_list), size=limit, replace=False))
        return [paths_list[i] for i in keep]

    return subset(train, max_frames), subset(held, heldout_frames)


def _load_u8(frame_paths, size: int) -> torch.Tensor:
    from arforcing.data.images import load_frames

    chunks = []
    for start in range(0, len(frame_paths), 512):
        x = load_frames(frame_paths[start : start + 512], size, workers=2)
        chunks.append(((x + 1) * 127.5).round().clamp(0, 255).to(torch.uint8))
    return torch.cat(chunks) if chunks else torch.empty(0, 3, size, size, dtype=torch.uint8)


def train_learned_vae(root: str | Path, datasets: Sequence[str], out: str | Path, *, size: int,
                      model_cfg: LearnedVAEConfig, cfg: VAETrainConfig, splits: str | Path | None = None,
                      max_frames: int = 20000, heldout_frames: int = 512, force: bool = False,
                      log: Callable[[str], None] = print) -> dict:
    """Train the learned VAE on the frames of `datasets` under `root` and save it to `out`.

    Returns a summary (out, params and the held-out metrics). Refuses to replace a model in `out`
    unless `force`."""
    from arforcing.tokenizers.learned_vae import METADATA_FILE, save_learned_vae

    out = Path(out)
    if (out / METADATA_FILE).exists() and not force:
        raise ValueError(f"{out} already holds a learned VAE; pass --force to replace it")
    t0 = time.perf_counter()
    train_paths, held_paths = _frame_paths(Path(root), datasets, Path(splits) if splits else None, cfg.seed,
                                           max_frames, heldout_frames, log)
    if not train_paths:
        raise ValueError(f"no training frames found under {root} for datasets {', '.join(datasets)}")
    train_u8, held_u8 = _load_u8(train_paths, size), _load_u8(held_paths, size)
    log(f"loaded {len(train_u8)} training and {len(held_u8)} held-out frames at {size} px "
        f"in {time.perf_counter() - t0:.0f} s")
    if not len(held_u8):
        log("no held-out trajectories: no held-out PSNR will be reported")
    result = train_vae(train_u8, model_cfg, cfg, heldout_u8=held_u8 if len(held_u8) else None, log=log)
    saved = save_learned_vae(
        result.vae, out, config=model_cfg, image_size=size, scale_factor=result.scale_factor,
        shift_factor=result.shift_factor,
        extra={"datasets": list(datasets), "root": str(root), "n_train_frames": len(train_u8),
               "metrics": result.metrics, "history": result.history},
    )
    params = sum(p.numel() for p in result.vae.parameters())
    log(f"saved learned-vae ({params:,} parameters, latent scale {result.scale_factor:.4f}, "
        f"shift {result.shift_factor:.4f}) to {saved}; train time {result.metrics['train_time_s']:.0f} s")
    return {"out": str(saved), "params": params, **{k: v for k, v in result.metrics.items() if k != "train_config"}}
