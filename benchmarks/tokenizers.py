"""Tokenizer and latent-cache throughput on CPU.

Measures encode / decode milliseconds per image for `pixel` and `learned-vae` (a trained
directory via --learned-vae DIR, else a freshly initialised model of the given --channels:
speed does not depend on the weights), and the frames/s of `build_latent_cache` on a dataset
(`--data ROOT --dataset NAME`), JPEG decoding included.

    .venv/bin/python benchmarks/tokenizers.py --size 32 [--learned-vae DIR] [--data ROOT --dataset NAME] [--json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time

import torch


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--learned-vae", default=None, help="a directory from `arforcing tokenizer train`")
    p.add_argument("--channels", default="16,32,64", help="architecture when no --learned-vae is given")
    p.add_argument("--data", default=None)
    p.add_argument("--dataset", default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from arforcing.tokenizers import PixelTokenizer
    from arforcing.tokenizers.sd_vae import AutoencoderKLTokenizer

    if args.learned_vae:
        from arforcing.tokenizers import get_tokenizer

        vae_tok = get_tokenizer("learned-vae", path=args.learned_vae, batch_size=args.batch)
    else:
        from arforcing.tokenizers.learned_vae import LearnedVAEConfig, build_autoencoder

        channels = tuple(int(c) for c in args.channels.split(","))
        cfg = LearnedVAEConfig(block_out_channels=channels, norm_num_groups=min(channels) // 2)
        vae_tok = AutoencoderKLTokenizer(build_autoencoder(cfg, args.size), name="learned-vae", scale=1.0,
                                         sample=False, batch_size=args.batch)
    x = torch.rand(args.batch, 3, args.size, args.size) * 2 - 1
    rows = []
    for tok in (PixelTokenizer(resolution=args.size // 4, batch_size=args.batch), vae_tok):
        z = tok.encode(x)
        enc = _time(lambda: tok.encode(x), args.repeats)
        dec = _time(lambda: tok.decode(z), args.repeats)
        rows.append({"tokenizer": tok.name, "identity": tok.identity(), "size": args.size,
                     "latent_shape": list(z.shape[1:]), "batch": args.batch,
                     "encode_ms_per_image": round(1000 * enc / args.batch, 3),
                     "decode_ms_per_image": round(1000 * dec / args.batch, 3)})
    if args.data and args.dataset:
        from arforcing.data.format import DatasetPaths
        from arforcing.data.latent_cache import build_latent_cache

        for tok in (PixelTokenizer(resolution=args.size // 4), vae_tok):
            out = tempfile.mkdtemp(prefix="cache_bench_")
            try:
                t0 = time.perf_counter()
                cache = build_latent_cache(DatasetPaths(args.data, args.dataset), tok, args.size, out,
                                           batch_size=args.batch, workers=2, log=lambda s: None)
                dt = time.perf_counter() - t0
                rows.append({"cache_build": tok.name, "frames": cache.meta["n_frames"],
                             "frames_per_s": round(cache.meta["n_frames"] / dt, 1), "wall_s": round(dt, 1)})
            finally:
                shutil.rmtree(out, ignore_errors=True)
    for row in rows:
        print(json.dumps(row) if args.json else "  ".join(f"{k}={v}" for k, v in row.items()))


if __name__ == "__main__":
    main()
