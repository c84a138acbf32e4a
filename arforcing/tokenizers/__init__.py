"""Tokenizers: images in [-1, 1] <-> latents, behind one small interface (`Tokenizer`).

- `pixel`: the box-downsampled image is the latent (no weights; the embedded world, tests);
- `sd-vae`: the Stable Diffusion VAE via diffusers (NWM's latents, x 0.18215);
- `learned-vae`: a small AutoencoderKL trained on a world's frames (`arforcing tokenizer train`).

diffusers is only imported when an `sd-vae` / `learned-vae` tokenizer is built.
"""

from __future__ import annotations

from arforcing.tokenizers.base import Tokenizer, TokenizerUnavailableError
from arforcing.tokenizers.pixel import PixelTokenizer

TOKENIZERS = ("pixel", "sd-vae", "learned-vae")

__all__ = ["TOKENIZERS", "PixelTokenizer", "Tokenizer", "TokenizerUnavailableError", "get_tokenizer"]


def get_tokenizer(name: str, **kwargs) -> Tokenizer:
    """Build a tokenizer by name.

    pixel:       `resolution=None`, `device`, `batch_size`
    sd-vae:      `path=None` (local dir or Hub id; default stabilityai/sd-vae-ft-ema), `sample=True`,
                 `scale=0.18215`, `device`, `batch_size`, `dtype`, `cache_dir`
    learned-vae: `path` (a directory from `arforcing tokenizer train`, required), `sample=False`,
                 `device`, `batch_size`
    """
    key = name.replace("_", "-").lower()
    if key == "pixel":
        if kwargs.pop("path", None) is not None:
            raise ValueError("the pixel tokenizer has no weights; do not pass a path")
        return PixelTokenizer(**kwargs)
    if key == "sd-vae":
        from arforcing.tokenizers.sd_vae import SDVAETokenizer

        return SDVAETokenizer(**kwargs)
    if key == "learned-vae":
        from arforcing.tokenizers.learned_vae import LearnedVAETokenizer

        if kwargs.get("path") is None:
            raise ValueError("the learned-vae tokenizer needs path=DIR (a directory written by `arforcing tokenizer train`)")
        return LearnedVAETokenizer(**kwargs)
    raise ValueError(f"unknown tokenizer {name!r}; expected one of {', '.join(TOKENIZERS)}")
