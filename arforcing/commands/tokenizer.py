"""`arforcing tokenizer`: train the small learned VAE on a world's frames; build latent caches."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one integer")
    return values


def register(subparsers) -> None:
    parser = subparsers.add_parser("tokenizer", help="learned VAE training and latent caches")
    sub = parser.add_subparsers(dest="tokenizer_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: parser.print_help() or 2)

    tr = sub.add_parser("train", help="train a small AutoencoderKL (learned-vae) on datasets' frames (CPU-sized)")
    tr.add_argument("--data", type=Path, required=True, help="dataset root (ROOT/<dataset>/<traj>/...)")
    tr.add_argument("--datasets", required=True, help="comma-separated dataset names under ROOT")
    tr.add_argument("--splits", type=Path, default=None, help="splits folder (default ROOT/data_splits)")
    tr.add_argument("--out", type=Path, required=True, help="output directory (diffusers save_pretrained + tokenizer.json)")
    tr.add_argument("--size", type=int, default=64, help="image size the VAE is trained at (default 64)")
    tr.add_argument("--steps", type=int, default=2000)
    tr.add_argument("--batch-size", type=int, default=16)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--channels", type=_int_list, default=(16, 32, 64),
                    help="block_out_channels; downsampling = 2**(levels-1) (default 16,32,64: x4)")
    tr.add_argument("--latent-channels", type=int, default=4)
    tr.add_argument("--layers-per-block", type=int, default=1)
    tr.add_argument("--norm-groups", type=int, default=8, help="GroupNorm groups (must divide every channel count)")
    tr.add_argument("--kl-weight", type=float, default=1e-4)
    tr.add_argument("--l1-weight", type=float, default=1.0)
    tr.add_argument("--mse-weight", type=float, default=1.0)
    tr.add_argument("--edge-weight", type=float, default=0.5,
                    help="L1 on image gradients, a cheap perceptual term (its measured effect: benchmarks/RESULTS.md)")
    tr.add_argument("--max-frames", type=int, default=20000, help="training frames kept in memory (seeded subset)")
    tr.add_argument("--heldout-frames", type=int, default=512, help="held-out frames for the PSNR (test split)")
    tr.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    tr.add_argument("--force", action="store_true", help="replace an existing model in --out")
    tr.set_defaults(func=_train)

    enc = sub.add_parser("encode", help="encode a dataset's frames into a latent cache (resumable)")
    enc.add_argument("root", type=Path, help="dataset root")
    enc.add_argument("--dataset", required=True)
    enc.add_argument("--tokenizer", required=True, choices=("pixel", "sd-vae", "learned-vae"))
    enc.add_argument("--path", "--vae", dest="path", default=None,
                     help="tokenizer weights: a directory (learned-vae, sd-vae) or a Hub id (sd-vae)")
    enc.add_argument("--resolution", type=int, default=None, help="pixel: latent resolution (default: --size)")
    enc.add_argument("--sample", choices=("default", "yes", "no"), default="default",
                     help="sample the VAE posterior (sd-vae default yes, as NWM; learned-vae default no)")
    enc.add_argument("--size", type=int, required=True, help="image size fed to the tokenizer")
    enc.add_argument("--out", type=Path, required=True, help="cache directory")
    enc.add_argument("--batch-size", type=int, default=64)
    enc.add_argument("--dtype", choices=("float16", "float32"), default="float16")
    enc.add_argument("--seed", type=int, default=0, help="posterior sampling seed")
    enc.add_argument("--device", default="cpu")
    enc.add_argument("--workers", type=int, default=2, help="JPEG decoding threads")
    enc.add_argument("--splits", type=Path, default=None)
    enc.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    enc.set_defaults(func=_encode)


# --------------------------------------------------------------------------- train
def _train(args: argparse.Namespace) -> int:
    import torch

    from arforcing.tokenizers.learned_vae import LearnedVAEConfig
    from arforcing.tokenizers.train_vae import VAETrainConfig, train_learned_vae

    torch.set_num_threads(args.threads)
    model_cfg = LearnedVAEConfig(block_out_channels=args.channels, layers_per_block=args.layers_per_block,
                                 latent_channels=args.latent_channels, norm_num_groups=args.norm_groups)
    cfg = VAETrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                         kl_weight=args.kl_weight, l1_weight=args.l1_weight, mse_weight=args.mse_weight,
                         edge_weight=args.edge_weight)
    summary = train_learned_vae(args.data, [d.strip() for d in args.datasets.split(",") if d.strip()], args.out,
                                size=args.size, model_cfg=model_cfg, cfg=cfg, splits=args.splits,
                                max_frames=args.max_frames, heldout_frames=args.heldout_frames, force=args.force)
    print(json.dumps(summary))
    return 0


# --------------------------------------------------------------------------- encode
def _encode(args: argparse.Namespace) -> int:
    import torch

    from arforcing.data.format import DatasetPaths
    from arforcing.data.latent_cache import build_latent_cache
    from arforcing.tokenizers import get_tokenizer

    if args.threads:
        torch.set_num_threads(args.threads)
    kwargs: dict = {"device": args.device, "batch_size": args.batch_size}
    if args.tokenizer == "pixel":
        if args.path:
            raise ValueError("--path/--vae is not used by the pixel tokenizer")
        kwargs["resolution"] = args.resolution
    else:
        kwargs["path"] = args.path
        if args.sample != "default":
            kwargs["sample"] = args.sample == "yes"
    tok = get_tokenizer(args.tokenizer, **kwargs)
    paths = DatasetPaths(args.root, args.dataset, args.splits)
    t0 = time.perf_counter()
    cache = build_latent_cache(paths, tok, args.size, args.out, batch_size=args.batch_size, dtype=args.dtype,
                               seed=args.seed, workers=args.workers, progress=True, log=print)
    n = cache.meta["n_frames"]
    print(f"latent cache {args.out}: {len(cache.names)} trajectories, {n} frames, latents "
          f"{tuple(cache.latent_shape)} {cache.meta['dtype']} ({time.perf_counter() - t0:.1f} s); "
          f"tokenizer {cache.tokenizer_identity}")
    return 0
