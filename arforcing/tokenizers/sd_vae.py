"""`sd-vae`: the Stable Diffusion VAE (diffusers `AutoencoderKL`), as NWM encodes its frames.

NWM encodes with `vae.encode(x).latent_dist.sample() * 0.18215` and decodes with
`vae.decode(z / 0.18215).sample` clipped to [-1, 1]; 224 px frames give 4 x 28 x 28 latents.
`AutoencoderKLTokenizer` is the shared wrapper; `learned_vae` reuses it for our small VAE.
diffusers is imported lazily, when a model is built: importing it takes seconds (benchmarks/RESULTS.md,
"CLI start-up").
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from arforcing.tokenizers.base import Tokenizer, TokenizerUnavailableError, state_dict_digest

DEFAULT_SD_VAE = "stabilityai/sd-vae-ft-ema"
SD_VAE_SCALE = 0.18215  # the latent scale of Stable Diffusion v1 / NWM


class AutoencoderKLTokenizer(Tokenizer):
    """Wraps a diffusers `AutoencoderKL`: latent = (z - shift) * scale.

    `sample=True` draws z from the posterior, `z = mean + std * noise` with the noise the base
    class draws from the caller's generator (the same formula as diffusers'
    `latent_dist.sample(generator)`); `sample=False` uses the posterior mean (its mode).
    """

    def __init__(
        self,
        vae: torch.nn.Module,
        *,
        name: str,
        scale: float,
        shift: float = 0.0,
        sample: bool = True,
        device: str | torch.device = "cpu",
        batch_size: int = 16,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(device=device, batch_size=batch_size)
        self.name = name
        self.vae = vae.eval().requires_grad_(False).to(self.device)
        if next(self.vae.parameters()).dtype != dtype:  # only cast when asked (diffusers warns on any cast)
            self.vae.to(dtype=dtype)
        self.scale = float(scale)
        self.shift = float(shift)
        self.sample = bool(sample)
        self.dtype = dtype
        self._digest: str | None = None

    @property
    def stochastic(self) -> bool:
        return self.sample

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    def to(self, device: str | torch.device) -> "AutoencoderKLTokenizer":
        super().to(device)
        self.vae.to(self.device)
        return self

    def identity(self) -> str:
        if self._digest is None:
            self._digest = state_dict_digest(self.vae)
        mode = "sample" if self.sample else "mode"
        return f"{self.name}(weights={self._digest},scale={self.scale!r},shift={self.shift!r},encode={mode})"

    def latent_shape(self, image_size: int) -> tuple[int, int, int]:
        f = self.downsample_factor
        if image_size % f:
            raise ValueError(f"{self.name}: image size {image_size} is not divisible by the VAE downsampling factor {f}")
        return (int(self.vae.config.latent_channels), image_size // f, image_size // f)

    def _encode_batch(self, images: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        dist = self.vae.encode(images.to(self.dtype)).latent_dist
        z = dist.mean.float()
        if noise is not None:
            z = z + dist.std.float() * noise
        return (z - self.shift) * self.scale

    def _decode_batch(self, latents: torch.Tensor) -> torch.Tensor:
        z = latents / self.scale + self.shift
        return self.vae.decode(z.to(self.dtype)).sample.float()


def _looks_like_path(source: str) -> bool:
    # Hub ids are `name` or `org/name`; anything else (absolute, relative, nested) is a path.
    return source.startswith(("/", ".", "~")) or source.count("/") > 1 or "\\" in source


def load_autoencoder_kl(source: str, *, what: str, cache_dir: str | None = None) -> torch.nn.Module:
    """Load an `AutoencoderKL` from a local directory or a Hugging Face Hub id.

    A directory may hold the VAE itself (`config.json` + weights) or a full Stable Diffusion
    pipeline with the VAE in `vae/`. Failures raise `TokenizerUnavailableError` saying how to
    provide the weights on an offline machine.
    """
    from diffusers import AutoencoderKL  # lazy: heavy import

    from arforcing.utils.digest import verify_weights

    path = Path(source).expanduser()
    if path.is_dir():
        for file in sorted([*path.glob("*.safetensors"), *path.glob("vae/*.safetensors")]):
            verify_weights(file, unrecorded=False)  # e.g. a hub-cache snapshot: its blob names the digest
        if (path / "config.json").is_file():
            return AutoencoderKL.from_pretrained(path, low_cpu_mem_usage=False)
        if (path / "vae" / "config.json").is_file():
            return AutoencoderKL.from_pretrained(path, subfolder="vae", low_cpu_mem_usage=False)
        raise TokenizerUnavailableError(
            f"{what}: {path} has no config.json (nor vae/config.json); expected a directory written by "
            "AutoencoderKL.save_pretrained or `hf download <repo> --local-dir DIR`"
        )
    if _looks_like_path(source):
        raise TokenizerUnavailableError(f"{what}: VAE directory {path} does not exist")
    _verify_cached(source, cache_dir)
    try:
        return AutoencoderKL.from_pretrained(source, cache_dir=cache_dir, low_cpu_mem_usage=False)
    except Exception as err:  # hub errors come as OSError, ValueError or huggingface_hub types
        raise TokenizerUnavailableError(_offline_help(source, what, err)) from err


def _verify_cached(repo_id: str, cache_dir: str | None) -> None:
    """Check the weights of `repo_id` already in the hub cache against their blob digests."""
    from arforcing.utils.digest import verify_weights

    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:  # pragma: no cover
        return
    for name in ("diffusion_pytorch_model.safetensors", "vae/diffusion_pytorch_model.safetensors"):
        try:
            found = try_to_load_from_cache(repo_id, name, cache_dir=cache_dir)
        except Exception:  # an id the hub library refuses: from_pretrained reports it
            return
        if isinstance(found, str):
            verify_weights(found, unrecorded=False)


def _offline_help(repo_id: str, what: str, err: Exception) -> str:
    offline = os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0")
    cache = os.environ.get("HF_HUB_CACHE") or os.path.join(
        os.environ.get("HF_HOME", os.path.join(os.path.expanduser("~"), ".cache", "huggingface")), "hub"
    )
    why = "HF_HUB_OFFLINE is set" if offline else "the Hub could not be reached or the id is wrong"
    return (
        f"{what}: cannot load the VAE '{repo_id}' ({why}; {type(err).__name__}: {str(err).splitlines()[0][:200]}).\n"
        "Provide the weights in one of two ways:\n"
        f"  1. on a machine with internet run `hf download {repo_id} --local-dir sd-vae-ft-ema`, copy "
        "that directory here and pass it as the VAE path (`--vae DIR`, or get_tokenizer('sd-vae', path=DIR));\n"
        f"  2. copy a Hugging Face cache that holds it (models--{repo_id.replace('/', '--')}) into {cache} "
        "or point HF_HOME / HF_HUB_CACHE at a cache that does."
    )


class SDVAETokenizer(AutoencoderKLTokenizer):
    """The SD VAE: `path` is a local directory or a Hub id (default `stabilityai/sd-vae-ft-ema`).

    `sample=True` (NWM's choice) samples the posterior; `sample=False` takes its mode.
    """

    def __init__(
        self,
        path: str | os.PathLike | None = None,
        *,
        sample: bool = True,
        scale: float = SD_VAE_SCALE,
        device: str | torch.device = "cpu",
        batch_size: int = 16,
        dtype: torch.dtype = torch.float32,
        cache_dir: str | None = None,
    ):
        source = str(path) if path is not None else DEFAULT_SD_VAE
        vae = load_autoencoder_kl(source, what="sd-vae", cache_dir=cache_dir)
        super().__init__(
            vae, name="sd-vae", scale=scale, sample=sample, device=device, batch_size=batch_size, dtype=dtype
        )
        self.source = source
