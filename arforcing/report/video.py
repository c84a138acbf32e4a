"""Rollouts for the report as frame strips: one image per rollout, every frame of it once.

Frames are uint8 `(T, H, W, 3)`. A strip tiles them row-major, `cols` per row, at the size the page
shows them, or at the frames' own size when that is smaller: the page enlarges small frames (the
embedded world renders 32-64 px) with `image-rendering: pixelated`, which is a nearest-neighbour
enlargement, so pixels stay honest without storing k x k copies of each. Larger frames are
downscaled (antialiased) to the displayed size. A strip is PNG when that is about as small as
JPEG (flat synthetic content), else JPEG at quality 90 without chroma subsampling; a video codec
would need ffmpeg or PyAV, which the project does not depend on. The slider in the page picks a
frame by its tile position (html.py).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image

MIN_DISPLAY = 128  # frames smaller than this are shown enlarged by an integer factor
MAX_DISPLAY = 256  # frames larger than this are stored (and shown) downscaled to it
MAX_COLS = 16  # tiles per strip row (keeps strips of long rollouts well inside image size limits)
JPEG_QUALITY = 90
PNG_IF_WITHIN = 1.25  # PNG when it is at most this many times the JPEG's size


@dataclass(frozen=True)
class Strip:
    data: bytes
    mime: str
    n: int  # frames
    cols: int  # tiles per row
    frame_hw: tuple[int, int]  # stored tile size
    display_hw: tuple[int, int]  # shown tile size (CSS pixels)


def display_size(h: int, w: int, min_size: int = MIN_DISPLAY, max_size: int = MAX_DISPLAY) -> tuple[int, int]:
    """The size frames of `h x w` are shown at: small ones x ceil(min_size / h), large ones fit max_size."""
    if h < min_size:
        k = -(-min_size // h)
        return h * k, w * k
    if max(h, w) > max_size:
        s = max_size / max(h, w)
        return max(1, round(h * s)), max(1, round(w * s))
    return h, w


def _encode(img: Image.Image) -> tuple[bytes, str]:
    png, jpeg = io.BytesIO(), io.BytesIO()
    img.save(png, format="PNG", optimize=True)
    img.save(jpeg, format="JPEG", quality=JPEG_QUALITY, subsampling=0)
    if png.tell() <= PNG_IF_WITHIN * jpeg.tell():
        return png.getvalue(), "image/png"
    return jpeg.getvalue(), "image/jpeg"


def frame_strip(frames: np.ndarray, *, display_hw: tuple[int, int] | None = None,
                max_cols: int = MAX_COLS) -> Strip:
    """One image holding every frame of `frames` (T, H, W, 3) once, tiled `cols` per row."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise ValueError(f"frame_strip needs uint8 frames (T, H, W, 3) with T >= 1, got shape {frames.shape}")
    frames = frames.astype(np.uint8, copy=False)
    n, h, w = frames.shape[:3]
    shown = display_hw or display_size(h, w)
    if shown[0] < h:  # store at the displayed size
        frames = np.stack([np.asarray(Image.fromarray(f).resize((shown[1], shown[0]), Image.LANCZOS)) for f in frames])
        h, w = shown
    cols = min(n, max_cols)
    rows = -(-n // cols)
    canvas = np.zeros((rows * h, cols * w, 3), np.uint8)
    for k, f in enumerate(frames):
        r, c = divmod(k, cols)
        canvas[r * h:(r + 1) * h, c * w:(c + 1) * w] = f
    data, mime = _encode(Image.fromarray(canvas))
    return Strip(data, mime, n, cols, (h, w), tuple(shown))
