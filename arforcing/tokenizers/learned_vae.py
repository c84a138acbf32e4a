"""`learned-vae`: a small diffusers `AutoencoderKL` trained on a world's own frames.

A directory written by `save_learned_vae` (or `arforcing tokenizer train`) holds:
- `config.json` + `diffusion_pytorch_model.safetensors`: `AutoencoderKL.save_pretrained`, so
  any diffusers user can load it; `scaling_factor` / `shift_factor` are set in that config;
- `tokenizer.json`: our metadata (format tag, latent scale and shift computed from the data,
  the training image size, the training recipe and its measured results).
The latent scale is 1 / std of the training latents (as 0.18215 is for the SD VAE) and the
shift their mean, so the diffusion model sees latents of roughly unit variance.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from arforcing.tokenizers.base import TokenizerUnavailableError
from arforcing.tokenizers.sd_vae import AutoencoderKLTokenizer
from arforcing.utils.artifacts import manifest, read_manifest
from arforcing.utils.digest import file_record, verify_weights
from arforcing.utils.io import atomic_write_json

METADATA_FILE = "tokenizer.json"


@dataclass
class LearnedVAEConfig:
    """Architecture of the small VAE. Downsampling factor = 2 ** (len(block_out_channels) - 1).

    The cost on CPU is dominated by the full-resolution layers (the first channel count), the
    parameter count by the last ones. Step times of the default and of (32, 64, 128):
    benchmarks/RESULTS.md, "`learned-vae`".
    """

    block_out_channels: tuple[int, ...] = (16, 32, 64)  # 0.65 M parameters, x4 downsampling
    layers_per_block: int = 1
    latent_channels: int = 4
    norm_num_groups: int = 8
    mid_attention: bool = False

    def __post_init__(self):
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        if not self.block_out_channels:
            raise ValueError("learned-vae block_out_channels must name at least one level")
        for c in self.block_out_channels:
            if c % self.norm_num_groups:
                raise ValueError(
                    f"learned-vae: channel count {c} is not divisible by norm_num_groups={self.norm_num_groups}"
                )

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)


def build_autoencoder(config: LearnedVAEConfig, image_size: int, seed: int = 0) -> torch.nn.Module:
    """A freshly initialised `AutoencoderKL`; initialisation is a function of `seed` only.

    diffusers initialises from the global torch RNG, so we fork it (the caller's RNG state is
    restored afterwards) and seed the fork.
    """
    from diffusers import AutoencoderKL  # lazy: heavy import

    n = len(config.block_out_channels)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return AutoencoderKL(
            in_channels=3,
            out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * n,
            up_block_types=("UpDecoderBlock2D",) * n,
            block_out_channels=config.block_out_channels,
            layers_per_block=config.layers_per_block,
            latent_channels=config.latent_channels,
            norm_num_groups=config.norm_num_groups,
            sample_size=image_size,
            mid_block_add_attention=config.mid_attention,
        )


class LearnedVAETokenizer(AutoencoderKLTokenizer):
    """Our small VAE loaded from a directory written by `save_learned_vae`.

    Encodes with the posterior mode by default (a deterministic cache); `sample=True` samples.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        sample: bool = False,
        device: str | torch.device = "cpu",
        batch_size: int = 64,
    ):
        from diffusers import AutoencoderKL  # lazy: heavy import

        path = Path(path).expanduser()
        meta = read_metadata(path)
        for file in sorted(path.glob("*.safetensors")):
            verify_weights(file, unrecorded=False)  # against tokenizer.json's "files"
        vae = AutoencoderKL.from_pretrained(path, low_cpu_mem_usage=False)
        super().__init__(
            vae,
            name="learned-vae",
            scale=meta["scale_factor"],
            shift=meta["shift_factor"],
            sample=sample,
            device=device,
            batch_size=batch_size,
        )
        self.path = path
        self.metadata = meta
        self.image_size = int(meta["image_size"])


def read_metadata(path: str | Path) -> dict:
    """Read and check `tokenizer.json` of a learned-VAE directory."""
    path = Path(path)
    meta_file = path / METADATA_FILE
    if not path.is_dir():
        raise TokenizerUnavailableError(
            f"learned-vae: directory {path} does not exist; train one with `arforcing tokenizer train --out {path} ...`"
        )
    if not meta_file.is_file():
        raise TokenizerUnavailableError(
            f"learned-vae: {meta_file} is missing; {path} was not written by `arforcing tokenizer train`"
        )
    meta = read_manifest(meta_file, "learned-vae")
    for key in ("scale_factor", "shift_factor", "image_size", "config"):
        if key not in meta:
            raise ValueError(f"learned-vae: {meta_file} lacks the key {key!r}")
    return meta


def save_learned_vae(
    vae: torch.nn.Module,
    out: str | Path,
    *,
    config: LearnedVAEConfig,
    image_size: int,
    scale_factor: float,
    shift_factor: float,
    extra: dict | None = None,
) -> Path:
    """Write the VAE and its metadata to `out` atomically (a reader sees the old or the new model).

    Everything is written into `out.partial`, then swapped in with renames.
    """
    out = Path(out)
    partial = out.with_name(out.name + ".partial")
    old = out.with_name(out.name + ".old")
    for leftover in (partial, old):
        if leftover.exists():
            shutil.rmtree(leftover)
    vae.register_to_config(scaling_factor=float(scale_factor), shift_factor=float(shift_factor))
    vae.save_pretrained(partial, safe_serialization=True)
    meta = {
        **manifest("learned-vae"),
        "scale_factor": float(scale_factor),
        "shift_factor": float(shift_factor),
        "image_size": int(image_size),
        "latent_shape": [config.latent_channels] + [image_size // config.downsample_factor] * 2,
        "config": asdict(config),
        "params": int(sum(p.numel() for p in vae.parameters())),
        **(extra or {}),
        "files": {f.name: file_record(f) for f in sorted(partial.glob("*.safetensors"))},
    }
    atomic_write_json(partial / METADATA_FILE, meta)
    if out.exists():
        out.rename(old)
    partial.rename(out)
    if old.exists():
        shutil.rmtree(old)
    return out
