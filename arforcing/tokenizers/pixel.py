"""`pixel`: the image itself, box-downsampled to a low resolution, is the latent.

Used by the embedded world and by tests: no weights, exact, and cheap enough for CPU work.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from arforcing.tokenizers.base import Tokenizer


class PixelTokenizer(Tokenizer):
    """latent = area (box) average of the image down to `resolution x resolution`, 3 channels.

    `resolution=None` keeps the input size (identity). `decode` returns the latent as an image,
    upsampled (bilinear) when `decode(..., size=S)` asks for another size.
    """

    name = "pixel"
    bounded_latents = True

    def __init__(self, resolution: int | None = None, device: str | torch.device = "cpu", batch_size: int = 256):
        super().__init__(device=device, batch_size=batch_size)
        if resolution is not None and int(resolution) < 1:
            raise ValueError(f"pixel tokenizer resolution must be a positive integer, got {resolution}")
        self.resolution = None if resolution is None else int(resolution)

    def identity(self) -> str:
        return f"pixel(resolution={self.resolution if self.resolution is not None else 'input'},downsample=area)"

    def latent_shape(self, image_size: int) -> tuple[int, int, int]:
        r = self.resolution if self.resolution is not None else int(image_size)
        if r > image_size:
            raise ValueError(f"pixel tokenizer resolution {r} is larger than the image size {image_size}")
        return (3, r, r)

    def _encode_batch(self, images: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        if self.resolution is None or images.shape[-2:] == (self.resolution, self.resolution):
            return images.clone()
        if self.resolution > min(images.shape[-2:]):
            raise ValueError(
                f"pixel tokenizer resolution {self.resolution} is larger than the image size {tuple(images.shape[-2:])}"
            )
        # area interpolation is an exact box average when the size divides evenly, and a
        # weighted box average otherwise: no aliasing from point sampling.
        return F.interpolate(images, size=(self.resolution, self.resolution), mode="area")

    def _decode_batch(self, latents: torch.Tensor) -> torch.Tensor:
        if latents.shape[1] != 3:
            raise ValueError(f"pixel latents have 3 channels, got shape {tuple(latents.shape)}")
        return latents.clone()
