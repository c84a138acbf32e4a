"""The image pipeline: JPEG frame -> float32 (3, S, S) in [-1, 1], as NWM prepares its inputs.

Steps: decode to RGB, centre-crop to a 4:3 (width:height) aspect, resize to (S, S), scale to [-1, 1].

- Crop: a frame wider than 4:3 (or exactly 4:3) keeps its height and is cropped to width
  `int(h * 4/3)`, exactly as NWM's `CenterCropAR` (so 4:3 frames pass through untouched). A frame
  taller than 4:3 keeps its width and is cropped to height `int(w * 3/4)`. NWM does the same for
  portrait/square frames, but for landscape frames narrower than 4:3 (e.g. 5:4) it asks
  torchvision for a crop wider than the image, which *pads* black bars left and right; we crop
  the height instead. None of NWM's datasets has such frames, so outputs match NWM on them.
- Resize: PIL bilinear, which widens its filter when downscaling (i.e. antialiased). That is what
  NWM's `transforms.Resize((S, S))` does on PIL images, so frames prepared here match what
  NWM-trained checkpoints saw; a non-antialiased tensor resize would alias at 4x downscaling.
  Note the (S, S) target squashes 4:3 to 1:1, as NWM does.
- Range: `(x / 255 - 0.5) / 0.5`, the arithmetic of ToTensor + Normalize(0.5, 0.5).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torchvision.transforms.functional as TF
from PIL import Image, UnidentifiedImageError

from arforcing.data.format import DataFormatError

ASPECT = 4 / 3  # width / height after cropping


def center_crop_aspect(img: Image.Image, aspect: float = ASPECT) -> Image.Image:
    """Centre-crop a PIL image to width/height = `aspect` (see module docstring for the rule)."""
    w, h = img.size
    if w >= h * aspect:
        return TF.center_crop(img, [h, int(h * aspect)])
    return TF.center_crop(img, [int(w / aspect), w])


def open_rgb(path: str | os.PathLike) -> Image.Image:
    """Decode an image file fully to RGB; a corrupt or truncated file raises `DataFormatError`."""
    path = Path(path)
    try:
        with Image.open(path) as img:
            return img.convert("RGB")  # convert() forces the full decode inside the try
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing frame file") from None
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as err:
        raise DataFormatError(f"{path}: corrupt or truncated image ({err}); expected a decodable JPEG") from err


def pil_to_model(img: Image.Image, size: int) -> torch.Tensor:
    """Crop + resize + scale a PIL RGB image -> float32 (3, size, size) in [-1, 1]."""
    img = center_crop_aspect(img.convert("RGB")).resize((size, size), Image.BILINEAR)
    x = torch.from_numpy(np.asarray(img, dtype=np.uint8).copy()).permute(2, 0, 1)
    return x.float().div(255).sub(0.5).div(0.5)


def load_frame(path: str | os.PathLike, size: int) -> torch.Tensor:
    """One frame file -> float32 (3, size, size) in [-1, 1]."""
    if size < 1:
        raise ValueError(f"image size must be >= 1, got {size}")
    return pil_to_model(open_rgb(path), size)


def load_frames(paths: Sequence[str | os.PathLike], size: int, workers: int = 0) -> torch.Tensor:
    """Several frame files -> float32 (N, 3, size, size) in [-1, 1].

    `workers > 0` decodes in a thread pool (PIL releases the GIL while decoding); the order of the
    output always follows `paths`.
    """
    if not paths:
        return torch.empty(0, 3, size, size)
    if workers > 0 and len(paths) > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            frames = list(pool.map(lambda p: load_frame(p, size), paths))
    else:
        frames = [load_frame(p, size) for p in paths]
    return torch.stack(frames)


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """Images in [-1, 1], (3, H, W) or (B, 3, H, W) -> uint8 (H, W, 3) or (B, H, W, 3) (clamped, rounded)."""
    if images.ndim not in (3, 4) or images.shape[-3] != 3:
        raise ValueError(f"expected (3, H, W) or (B, 3, H, W) images, got {tuple(images.shape)}")
    x = ((images.detach().float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return x.movedim(-3, -1).cpu().numpy()
