"""Image metrics for world-model evaluation: PSNR, SSIM, LPIPS, DreamSim, FID.

`MetricSuite(names)` validates the names immediately (before any model or data is loaded), loads
the weights of the learned metrics it can find offline, and records for every metric it cannot run
*why* and *how to provide its weights*. Callers report skipped metrics as absent, never as zeros.

    suite = MetricSuite(["psnr", "ssim", "lpips", "fid"])
    suite.skipped          # {"lpips": "LPIPS AlexNet weights not found offline: put ... at ..."}
    suite.score_pairs(pred, target)   # {"psnr": (B,), "ssim": (B,)} float64 numpy
    suite.fid_features(images)        # (B, 2048) float32 numpy, or None when FID is not active
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from arforcing.metrics.fid import INCEPTION_FILE
from arforcing.metrics.perceptual import (
    ALEXNET_FILE,
    DREAMSIM_TYPE,
    DreamSimMetric,
    LPIPSMetric,
    MetricUnavailable,
    resolve_weights_file,
)
from arforcing.metrics.pixel import dequantize, psnr, quantize, ssim
from arforcing.utils.digest import sha256_file


@dataclass(frozen=True)
class MetricInfo:
    higher_is_better: bool
    per_sample: bool  # False: a set statistic (FID), one number per horizon
    label: str


METRICS: dict[str, MetricInfo] = {
    "psnr": MetricInfo(True, True, "PSNR (dB)"),
    "ssim": MetricInfo(True, True, "SSIM"),
    "lpips": MetricInfo(False, True, "LPIPS (AlexNet)"),
    "dreamsim": MetricInfo(False, True, "DreamSim (ensemble)"),
    "fid": MetricInfo(False, False, "FID (Inception 2048-d)"),
}
DEFAULT_METRICS = ("psnr", "ssim", "lpips", "dreamsim", "fid")
SUITE_METRICS = tuple(METRICS)
# Metrics of models trained on the evaluated world itself (arforcing.metrics.world_metrics): the
# visual evaluation adds them when given a metric-model directory, not through MetricSuite.
WORLD_METRICS: dict[str, MetricInfo] = {
    "idm_action_error": MetricInfo(False, True, "IDM action error (training-action std)"),
    "idm_action_floor": MetricInfo(False, True, "IDM action error on the true future (floor)"),
    "idm_action_error_cond": MetricInfo(False, True, "IDM action error on (true frame s-1, generated frame s)"),
    "idm_fd": MetricInfo(False, False, "Frechet distance (IDM features)"),
    "idm_kid": MetricInfo(False, False, "kernel distance, unbiased (IDM features)"),
    "idm_fd_ctx": MetricInfo(False, False, "Frechet distance of (context, frame) (IDM features)"),
}
METRICS.update(WORLD_METRICS)


def parse_metric_names(names: str | Sequence[str]) -> tuple[str, ...]:
    """'psnr,lpips' or ['psnr', 'lpips'] -> validated tuple; unknown names raise ValueError."""
    items = [n.strip().lower() for n in (names.split(",") if isinstance(names, str) else names)]
    items = [n for n in items if n]
    valid = f"valid metrics: {', '.join(SUITE_METRICS)} (and, with --world-metrics DIR, {', '.join(WORLD_METRICS)})"
    if not items:
        raise ValueError(f"no metric given; {valid}")
    unknown = [n for n in items if n not in METRICS]
    if unknown:
        raise ValueError(f"unknown metric(s) {', '.join(map(repr, unknown))}; {valid}")
    world = [n for n in items if n in WORLD_METRICS]
    if world:
        raise ValueError(f"{', '.join(world)}: computed by a world's metric models; pass --world-metrics DIR (trained "
                         "by `arforcing metrics train`) instead of naming them in --metrics")
    return tuple(dict.fromkeys(items))  # de-duplicated, order kept


@dataclass(frozen=True)
class MetricWeights:
    """Where the learned metrics' weights are. None = the default location (see docs/evaluation.md).

    alexnet: torchvision `alexnet-owt-7be5be79.pth` (default $TORCH_HOME/hub/checkpoints/).
    inception: torch-fidelity `weights-inception-2015-12-05-6726825d.pth` (default: same cache).
    dreamsim_cache: DreamSim's cache_dir (default $ARFORCING_DREAMSIM_CACHE, else ~/.cache/dreamsim).
    """

    alexnet: str | None = None
    inception: str | None = None
    dreamsim_cache: str | None = None

    def dreamsim_dir(self) -> Path:
        default = os.environ.get("ARFORCING_DREAMSIM_CACHE", str(Path.home() / ".cache" / "dreamsim"))
        return Path(self.dreamsim_cache or default).expanduser()


class MetricSuite:
    """The requested metrics, with those that cannot run here recorded in `.skipped`.

    Test hooks (stand-ins for real networks): `lpips_module` (an `lpips.LPIPS`, e.g. with
    `pnet_rand=True`), `dreamsim_model` (callable `(a, b) -> (B,)`), `fid_feature` (a module mapping
    uint8 `(B, 3, H, W)` to `(B, D)`). A stand-in is recorded as such in `describe()`.
    """

    def __init__(
        self,
        names: str | Sequence[str],
        *,
        weights: MetricWeights | None = None,
        device: str | torch.device = "cpu",
        lpips_module: torch.nn.Module | None = None,
        dreamsim_model=None,
        fid_feature: torch.nn.Module | None = None,
        verbose: bool = True,
    ):
        self.names = parse_metric_names(names)
        self.weights = weights or MetricWeights()
        self.device = torch.device(device)
        self.skipped: dict[str, str] = {}
        self.sources: dict[str, str] = {}
        self._lpips: LPIPSMetric | None = None
        self._dreamsim: DreamSimMetric | None = None
        self._fid: torch.nn.Module | None = None

        if "lpips" in self.names:
            if lpips_module is not None:
                self._lpips, self.sources["lpips"] = LPIPSMetric(lpips_module, device), "stand-in module (not real LPIPS)"
            else:
                self._load_real("lpips", self._load_lpips)
        if "fid" in self.names:
            if fid_feature is not None:
                self._fid, self.sources["fid"] = fid_feature.eval().to(self.device), "stand-in feature module (not real FID)"
            else:
                self._load_real("fid", self._load_inception)
        if "dreamsim" in self.names:
            if dreamsim_model is not None:
                self._dreamsim, self.sources["dreamsim"] = DreamSimMetric(dreamsim_model, device), "stand-in model (not real DreamSim)"
            else:
                self._load_real("dreamsim", self._load_dreamsim)
        for name in ("psnr", "ssim"):
            if name in self.names:
                self.sources[name] = "weight-free"
        if verbose:
            for name, reason in self.skipped.items():
                print(f"metric {name} SKIPPED: {reason}", file=sys.stderr)

    def _load_real(self, name: str, loader) -> None:
        try:
            self.sources[name] = loader()
        except MetricUnavailable as err:
            self.skipped[name] = str(err)

    def _load_lpips(self) -> str:
        path = resolve_weights_file(self.weights.alexnet, ALEXNET_FILE, "LPIPS AlexNet", "--alexnet-weights")
        self._lpips = LPIPSMetric.from_alexnet_file(path, self.device)
        return f"lpips v0.1 alex, trunk {path} (sha256 {sha256_file(path)[:16]})"

    def _load_inception(self) -> str:
        from arforcing.metrics.fid import InceptionFeatures

        path = resolve_weights_file(self.weights.inception, INCEPTION_FILE, "FID InceptionV3", "--inception-weights")
        self._fid = InceptionFeatures(path).to(self.device)
        return f"torch-fidelity InceptionV3 {path} (sha256 {sha256_file(path)[:16]})"

    def _load_dreamsim(self) -> str:
        # DreamSimMetric.from_cache restores the torch hub dir dreamsim moves, so order is free.
        self._dreamsim = DreamSimMetric.from_cache(self.weights.dreamsim_dir(), self.device)
        return f"dreamsim {DREAMSIM_TYPE}, cache {self.weights.dreamsim_dir()}"

    @property
    def active(self) -> tuple[str, ...]:
        """Requested metrics that will be computed, in request order."""
        return tuple(n for n in self.names if n not in self.skipped)

    @property
    def pairwise(self) -> tuple[str, ...]:
        return tuple(n for n in self.active if METRICS[n].per_sample)

    @property
    def fid_active(self) -> bool:
        return "fid" in self.active

    @torch.no_grad()
    def score_pairs(self, pred: torch.Tensor, target: torch.Tensor) -> dict[str, np.ndarray]:
        """Per-image metrics for `pred`, `target` `(B, 3, H, W)` in [-1, 1] -> {name: (B,) float64}.

        Both batches are first rounded to 8-bit levels (see `pixel.quantize`).
        """
        p = dequantize(quantize(pred))
        t = dequantize(quantize(target))
        fns = {"psnr": psnr, "ssim": ssim, "lpips": self._lpips, "dreamsim": self._dreamsim}
        return {name: fns[name](p, t).numpy().astype(np.float64) for name in self.pairwise}

    @torch.no_grad()
    def fid_features(self, images: torch.Tensor) -> np.ndarray | None:
        """`(B, 3, H, W)` in [-1, 1] -> `(B, D)` float32 FID features (None when FID is skipped)."""
        if self._fid is None:
            return None
        feats = self._fid(quantize(images).to(self.device))
        return feats.reshape(images.shape[0], -1).float().cpu().numpy()

    def describe(self) -> dict[str, dict]:
        """For the output JSON: per metric, its status, weights source or skip reason, direction."""
        out = {}
        for name in self.names:
            info = METRICS[name]
            entry = {"higher_is_better": info.higher_is_better, "per_sample": info.per_sample, "label": info.label}
            if name in self.skipped:
                entry.update(status="skipped", reason=self.skipped[name])
            else:
                entry.update(status="ok", source=self.sources.get(name, ""))
            out[name] = entry
        return out


__all__ = [
    "DEFAULT_METRICS",
    "METRICS",
    "MetricInfo",
    "MetricSuite",
    "MetricUnavailable",
    "MetricWeights",
    "SUITE_METRICS",
    "WORLD_METRICS",
    "parse_metric_names",
]
