"""Learned perceptual distances: LPIPS (AlexNet, the `lpips` package) and DreamSim (ensemble).

Both are what NWM reports. Neither is re-implemented: we only find their weights offline, call the
libraries and batch the calls. When weights are missing, the loaders raise `MetricUnavailable`
with the exact file or directory to provide, so a run can skip the metric loudly instead of
reporting a number that does not mean what its name says.
"""

from __future__ import annotations

import importlib.util
import os
import urllib.error
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F

from arforcing.metrics.pixel import to_unit

# torchvision's AlexNet (IMAGENET1K_V1) file name, as `torch.hub` caches it.
ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
DREAMSIM_TYPE = "ensemble"  # NWM calls dreamsim(pretrained=True) whose default type is the ensemble
DREAMSIM_SIZE = 224


class MetricUnavailable(RuntimeError):
    """A metric cannot run here (weights or package missing); the message says how to fix it."""


def hub_checkpoint(filename: str) -> Path:
    """Where `torch.hub` keeps a downloaded checkpoint: $TORCH_HOME/hub/checkpoints/<filename>."""
    return Path(torch.hub.get_dir()) / "checkpoints" / filename


def resolve_weights_file(explicit: str | os.PathLike | None, filename: str, what: str, flag: str) -> Path:
    """Return an existing weights file: `explicit` if given, else the torch hub cache entry."""
    if explicit is not None:
        path = Path(explicit).expanduser()
        if not path.is_file():
            raise MetricUnavailable(f"{what} weights file {path} (given by {flag}) does not exist")
        return path
    path = hub_checkpoint(filename)
    if not path.is_file():
        raise MetricUnavailable(
            f"{what} weights not found offline: put {filename} at {path} (the torch hub cache; "
            f"set TORCH_HOME to move it) or pass {flag} PATH"
        )
    return path


class LPIPSMetric:
    """LPIPS distance per image pair. `module`: an `lpips.LPIPS` instance (or a stand-in)."""

    name = "lpips"

    def __init__(self, module: torch.nn.Module, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.module = module.to(self.device).eval()

    @classmethod
    def from_alexnet_file(cls, path: str | os.PathLike, device: str | torch.device = "cpu") -> LPIPSMetric:
        """Real LPIPS v0.1 (AlexNet trunk from `path`, linear heads shipped inside `lpips`)."""
        import lpips

        # pnet_rand=True stops lpips asking torchvision to download AlexNet; we then load the
        # trunk ourselves (weights_only, so a hostile pickle cannot run code).
        with warnings.catch_warnings():  # lpips still uses torchvision's deprecated `pretrained=`
            warnings.simplefilter("ignore", UserWarning)
            module = lpips.LPIPS(net="alex", version="0.1", pretrained=True, pnet_rand=True, verbose=False)
        from arforcing.utils.digest import verify_weights

        verify_weights(path, unrecorded=False)  # a hub-cache download is checked against its blob digest
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
        load_alexnet_trunk(module.net, state, source=str(path))
        return cls(module, device)

    @torch.no_grad()
    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """pred, target `(B, 3, H, W)` in [-1, 1] (LPIPS' own input range) -> `(B,)` float64."""
        out = self.module(pred.float().to(self.device), target.float().to(self.device))
        return out.reshape(out.shape[0]).double().cpu()


def load_alexnet_trunk(net: torch.nn.Module, state: dict, source: str) -> None:
    """Copy torchvision AlexNet `features.<i>.*` tensors into lpips' `slice<j>.<i>.*` modules.

    lpips splits `alexnet().features` into slices but keeps each layer's index as its module name,
    so `slice2.3.weight` is `features.3.weight`. Every trunk tensor must be present and match.
    """
    own = net.state_dict()
    mapped = {}
    for key, tensor in own.items():
        _, index, param = key.split(".", 2)
        src_key = f"features.{index}.{param}"
        if src_key not in state:
            raise ValueError(f"{source}: key {src_key!r} missing; expected torchvision AlexNet weights")
        if tuple(state[src_key].shape) != tuple(tensor.shape):
            raise ValueError(
                f"{source}: {src_key} has shape {tuple(state[src_key].shape)}, expected {tuple(tensor.shape)}"
            )
        mapped[key] = state[src_key]
    net.load_state_dict(mapped, strict=True)


class DreamSimMetric:
    """DreamSim distance per image pair. `model`: the callable `dreamsim()` returns (or a stand-in)."""

    name = "dreamsim"

    def __init__(self, model, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.model = model

    @classmethod
    def from_cache(cls, cache_dir: str | os.PathLike, device: str | torch.device = "cpu") -> DreamSimMetric:
        if importlib.util.find_spec("dreamsim") is None:
            raise MetricUnavailable(
                "the dreamsim package is not installed: pip install 'arforcing[dreamsim]' "
                "(then provide its weights with --dreamsim-cache DIR)"
            )
        cache = Path(cache_dir).expanduser()
        how = (
            f"provide DreamSim '{DREAMSIM_TYPE}' weights in {cache} (--dreamsim-cache DIR): the "
            "unzipped DreamSim checkpoint folder plus, for the DINO member, "
            f"{cache}/facebookresearch_dino_main/ and {cache}/checkpoints/dino_vitb16_pretrain.pth"
        )
        if not cache.is_dir() or not any(cache.iterdir()):
            raise MetricUnavailable(f"DreamSim weights not found offline: {how}")
        from dreamsim import dreamsim

        # dreamsim() calls torch.hub.set_dir(cache_dir) for the whole process; restore it so the
        # LPIPS/Inception lookups that follow still use the normal cache.
        hub_dir = torch.hub.get_dir()
        try:
            model, _ = dreamsim(pretrained=True, device=str(device), cache_dir=str(cache), dreamsim_type=DREAMSIM_TYPE)
        except (OSError, RuntimeError, urllib.error.URLError) as err:
            # Offline, a missing file surfaces as a failed download; say what to provide instead.
            raise MetricUnavailable(f"DreamSim could not load its weights ({err}); {how}") from err
        finally:
            torch.hub.set_dir(hub_dir)
        return cls(model, device)

    @torch.no_grad()
    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """pred, target `(B, 3, H, W)` in [-1, 1] -> `(B,)` float64 DreamSim distances.

        DreamSim's own preprocessing resizes a PIL image to 224x224 (bicubic) and maps it to [0, 1];
        we do the same on tensors (antialiased bicubic).
        """
        a = _dreamsim_input(pred).to(self.device)
        b = _dreamsim_input(target).to(self.device)
        return self.model(a, b).reshape(a.shape[0]).double().cpu()


def _dreamsim_input(images: torch.Tensor) -> torch.Tensor:
    x = to_unit(images)
    if x.shape[-2:] != (DREAMSIM_SIZE, DREAMSIM_SIZE):
        x = F.interpolate(x, size=(DREAMSIM_SIZE, DREAMSIM_SIZE), mode="bicubic", antialias=True, align_corners=False)
    return x.clamp(0.0, 1.0)
