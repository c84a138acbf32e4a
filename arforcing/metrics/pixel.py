"""Weight-free per-image metrics: PSNR and SSIM.

Every metric here takes a batch of predicted and target images `(B, 3, H, W)` in [-1, 1] and
returns one value per image `(B,)` as float64. Images are mapped to [0, 1] (data range 1) first.
"""

from __future__ import annotations

import torch

# PSNR of two identical images is +inf; a floor on the MSE keeps means finite. 1e-10 caps PSNR at
# 100 dB, about what a single one-level difference in one channel of a 224x224 8-bit image gives,
# so the cap only ever applies to (near-)identical images, e.g. copy-last on a static scene.
_MSE_FLOOR = 1e-10
# torchmetrics' SSIM uses an 11x11 Gaussian window (sigma 1.5), the standard Wang et al. setting.
SSIM_KERNEL = 11


def to_unit(images: torch.Tensor) -> torch.Tensor:
    """[-1, 1] -> [0, 1], clamped (decoders may overshoot slightly)."""
    return ((images.float() + 1.0) / 2.0).clamp(0.0, 1.0)


def quantize(images: torch.Tensor) -> torch.Tensor:
    """Round images in [-1, 1] to 8-bit levels, returned as uint8 `(B, 3, H, W)`.

    NWM writes every generated and ground-truth frame to PNG before scoring, so its metrics see
    8-bit images; quantising here reproduces that without touching the disk.
    """
    return torch.round(to_unit(images) * 255.0).to(torch.uint8)


def dequantize(images_u8: torch.Tensor) -> torch.Tensor:
    """uint8 `(B, 3, H, W)` -> float32 in [-1, 1]."""
    return images_u8.float() / 127.5 - 1.0


def _check_pair(pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape or pred.dim() != 4 or pred.shape[1] != 3:
        raise ValueError(
            f"metrics expect two image batches of the same shape (B, 3, H, W); got "
            f"{tuple(pred.shape)} and {tuple(target.shape)}"
        )


def psnr(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB per image, data range 1: 10 log10(1 / MSE). -> (B,)"""
    _check_pair(pred, target)
    mse = (to_unit(pred).double() - to_unit(target).double()).pow(2).mean(dim=(1, 2, 3))
    return 10.0 * torch.log10(1.0 / mse.clamp_min(_MSE_FLOOR))


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Structural similarity per image (torchmetrics, Gaussian 11x11 window, sigma 1.5). -> (B,)"""
    _check_pair(pred, target)
    if min(pred.shape[-2:]) < SSIM_KERNEL:
        raise ValueError(
            f"SSIM needs images of at least {SSIM_KERNEL}x{SSIM_KERNEL} pixels; got "
            f"{pred.shape[-2]}x{pred.shape[-1]}"
        )
    # Imported here: torchmetrics takes seconds to import and most callers never need SSIM.
    from torchmetrics.functional.image import structural_similarity_index_measure

    values = structural_similarity_index_measure(
        to_unit(pred).double(), to_unit(target).double(), data_range=1.0, reduction="none"
    )
    return values.reshape(-1)
