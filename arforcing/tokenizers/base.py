"""The `Tokenizer` interface: images in [-1, 1] <-> the latents the world model sees.

Every tokenizer (pixel, sd-vae, learned-vae) implements two per-batch hooks; the base class
handles batching, `torch.no_grad`, devices, dtypes and the output size of `decode`, so the
latent cache, the trainer, rollouts and metrics all call the same four methods.
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod

import torch
import torch.nn.functional as F


class TokenizerUnavailableError(FileNotFoundError):
    """A tokenizer's weights cannot be found (offline, wrong path); the message says how to provide them."""


class Tokenizer(ABC):
    """Maps images `(B, 3, H, W)` in [-1, 1] to latents `(B, C, h, w)` and back.

    Subclasses implement `_encode_batch(images, noise)`, `_decode_batch(latents)`,
    `latent_shape(image_size)` and `identity()`, and set `name`.
    Inputs may live on any device; they are processed on `self.device` in chunks of
    `batch_size` and returned on the device the input came from, as float32.
    """

    name: str = "tokenizer"
    # latents are images in [-1, 1] (pixel space), so clipping a sampled x0 to [-1, 1] is clipping the
    # image; a learned latent is unbounded (unit variance), and clipping it would cut real values
    bounded_latents: bool = False

    def __init__(self, device: str | torch.device = "cpu", batch_size: int = 64):
        if batch_size < 1:
            raise ValueError(f"tokenizer batch_size must be >= 1, got {batch_size}")
        self.device = torch.device(device)
        self.batch_size = int(batch_size)

    # -- what subclasses provide -------------------------------------------------------------
    @abstractmethod
    def identity(self) -> str:
        """A string that changes whenever the encoding would change (config, weights, scale)."""

    @abstractmethod
    def latent_shape(self, image_size: int) -> tuple[int, int, int]:
        """`(C, h, w)` of the latent of a square `image_size` image."""

    @abstractmethod
    def _encode_batch(self, images: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        """images `(b, 3, H, W)` on `self.device` -> latents `(b, C, h, w)`.

        `noise` is `None` for a deterministic encode, else standard-normal `(b, C, h, w)`
        on `self.device` for tokenizers that sample a posterior.
        """

    @abstractmethod
    def _decode_batch(self, latents: torch.Tensor) -> torch.Tensor:
        """latents `(b, C, h, w)` on `self.device` -> images `(b, 3, H, W)` in [-1, 1]."""

    @property
    def stochastic(self) -> bool:
        """True when `encode` draws noise (then pass a `generator` for reproducible latents)."""
        return False

    # -- the shared public API ---------------------------------------------------------------
    def to(self, device: str | torch.device) -> "Tokenizer":
        self.device = torch.device(device)
        return self

    @torch.no_grad()
    def encode(self, images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """images `(B, 3, H, W)` in [-1, 1] -> latents `(B, C, h, w)` float32.

        For a stochastic tokenizer the noise for all B images is drawn at once from
        `generator` (on the generator's device) before batching, so the result does not
        depend on `batch_size`. Without a generator a fresh default generator seeded 0 is
        used: library code never touches the global RNG.
        """
        self._check_images(images)
        out_device = images.device
        noise = None
        if self.stochastic:
            c, h, _ = self.latent_shape(images.shape[-2])
            w = self.latent_shape(images.shape[-1])[2]
            gen = generator if generator is not None else torch.Generator().manual_seed(0)
            noise = torch.randn((images.shape[0], c, h, w), generator=gen, device=gen.device)
        chunks = []
        for start in range(0, images.shape[0], self.batch_size):
            batch = images[start : start + self.batch_size].to(self.device, torch.float32)
            nb = None if noise is None else noise[start : start + self.batch_size].to(self.device)
            chunks.append(self._encode_batch(batch, nb).float().to(out_device))
        if not chunks:
            c, h, w = self.latent_shape(images.shape[-1])
            return images.new_zeros((0, c, h, w))
        return torch.cat(chunks)

    @torch.no_grad()
    def decode(self, latents: torch.Tensor, size: int | None = None) -> torch.Tensor:
        """latents `(B, C, h, w)` -> images `(B, 3, H, W)` float32 in [-1, 1].

        `size` resizes the decoded images to `size x size` (bilinear, antialiased) when it
        differs from the decoder's native output; `None` keeps the native size.
        """
        if latents.ndim != 4:
            raise ValueError(f"{self.name}.decode expects latents (B, C, h, w), got shape {tuple(latents.shape)}")
        out_device = latents.device
        chunks = []
        for start in range(0, latents.shape[0], self.batch_size):
            batch = latents[start : start + self.batch_size].to(self.device, torch.float32)
            img = self._decode_batch(batch).float()
            if size is not None and img.shape[-1] != size:
                img = F.interpolate(img, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
            chunks.append(img.clamp_(-1.0, 1.0).to(out_device))
        if not chunks:
            return latents.new_zeros((0, 3, size or 0, size or 0))
        return torch.cat(chunks)

    def _check_images(self, images: torch.Tensor) -> None:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"{self.name}.encode expects images (B, 3, H, W), got shape {tuple(images.shape)}")
        if not images.is_floating_point():
            raise ValueError(f"{self.name}.encode expects float images in [-1, 1], got dtype {images.dtype}")

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.identity()} on {self.device}>"


def state_dict_digest(module: torch.nn.Module, length: int = 16) -> str:
    """A short sha256 of a module's parameters and buffers (names, shapes, dtypes, values).

    Used in `identity()` so that a cache built with one set of weights is never read as if it
    came from another, wherever the weights were loaded from.
    """
    digest = hashlib.sha256()
    for key, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().to("cpu").contiguous()
        digest.update(f"{key}:{tuple(t.shape)}:{t.dtype}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:length]
