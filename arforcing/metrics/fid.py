"""FID (2048-d Inception pool features) via torchmetrics / torch-fidelity.

FID is a property of two *sets* of images, so it is computed per horizon over all samples, as NWM
does. To make long evaluations resumable the features are extracted per batch (and stored by the
caller); the distance itself is then torchmetrics' `FrechetInceptionDistance` fed those stored
features through an identity "feature extractor". Feature extraction and distance are therefore both
the library's code; nothing is re-derived here.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from arforcing.metrics.perceptual import MetricUnavailable, resolve_weights_file

# torch-fidelity's InceptionV3 (TF 2015-12-05 weights, the ones every FID paper uses).
INCEPTION_FILE = "weights-inception-2015-12-05-6726825d.pth"
FID_DIMS = 2048


class InceptionFeatures(torch.nn.Module):
    """uint8 images `(B, 3, H, W)` -> `(B, 2048)` float features (resized to 299 inside)."""

    def __init__(self, weights_path: str | os.PathLike):
        super().__init__()
        path = Path(weights_path)
        # torch-fidelity loads the file with weights_only=False; vet it with weights_only=True first
        # so an untrusted pickle is refused before it can run code.
        from arforcing.utils.digest import verify_weights

        verify_weights(path, unrecorded=False)  # a hub-cache download is checked against its blob digest
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or "Mixed_7c.branch_pool.conv.weight" not in state:
            raise ValueError(f"{path}: not torch-fidelity InceptionV3 weights ({INCEPTION_FILE})")
        from torchmetrics.image.fid import NoTrainInceptionV3

        self.net = NoTrainInceptionV3(
            name="inception-v3-compat", features_list=[str(FID_DIMS)], feature_extractor_weights_path=str(path)
        )
        self.num_features = FID_DIMS

    @torch.no_grad()
    def forward(self, images_u8: torch.Tensor) -> torch.Tensor:
        return self.net(images_u8).reshape(images_u8.shape[0], -1)


def load_inception(weights: str | os.PathLike | None = None) -> InceptionFeatures:
    """The real FID feature extractor from `weights` or the torch hub cache; else MetricUnavailable."""
    path = resolve_weights_file(weights, INCEPTION_FILE, "FID InceptionV3", "--inception-weights")
    return InceptionFeatures(path)


class _StoredFeatures(torch.nn.Module):
    """Identity 'extractor': lets torchmetrics' FID consume features we already computed."""

    def __init__(self, num_features: int):
        super().__init__()
        self.num_features = num_features

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features


def fid_from_features(real: np.ndarray, fake: np.ndarray) -> float:
    """FID between two feature sets `real (N, D)` and `fake (M, D)` (N, M >= 2).

    Uses torchmetrics' accumulation (float64 sums) and its Fréchet distance
    ||mu_r - mu_f||^2 + Tr(S_r + S_f - 2 (S_r S_f)^(1/2)).
    """
    real = np.asarray(real)
    fake = np.asarray(fake)
    if real.ndim != 2 or fake.ndim != 2 or real.shape[1] != fake.shape[1]:
        raise ValueError(f"FID needs two (N, D) feature arrays with the same D; got {real.shape} and {fake.shape}")
    if len(real) < 2 or len(fake) < 2:
        raise ValueError(f"FID needs at least 2 images per set; got {len(real)} real and {len(fake)} generated")
    from torchmetrics.image.fid import FrechetInceptionDistance

    metric = FrechetInceptionDistance(feature=_StoredFeatures(real.shape[1]))
    metric.update(torch.from_numpy(real).double(), real=True)
    metric.update(torch.from_numpy(fake).double(), real=False)
    return float(metric.compute())


__all__ = ["FID_DIMS", "INCEPTION_FILE", "InceptionFeatures", "MetricUnavailable", "fid_from_features", "load_inception"]
