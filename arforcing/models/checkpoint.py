"""CDiT weights on disk: import NWM `.pth.tar` checkpoints; save/load our safetensors format.

Our format is a directory (`utils.artifacts` kind `cdit`; 0.1 wrote "arforcing-cdit", version 1):
    config.json          {"format": "arforcing.cdit/1", "model": <registry name or null>,
                          "kwargs": <CDiT constructor kwargs>, "ema_file": <file with EMA weights or null>,
                          "metadata": {...}, "files": {<weights file>: {"sha256", "bytes"}}}
    model.safetensors    the model weights
    ema.safetensors      optional EMA weights
Every file is written atomically and config.json last, so a directory with a config is complete.
`load_model` checks each weights file against its recorded digest first
(`arforcing.utils.digest.verify_weights`); directories written before digests were recorded load
unchecked.

NWM checkpoints are `torch.save`d dicts `{"model", "ema", "opt", "args", "epoch", "train_steps"}`
(keys possibly prefixed `module.` by DDP or `_orig_mod.` by torch.compile); NWM evaluates "ema".
They are read with `torch.load(weights_only=True)` (argparse.Namespace allowed, it is a plain
attribute bag); anything needing full unpickling requires `allow_unsafe_pickle=True`.
"""

from __future__ import annotations

import argparse
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.nn as nn
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

from arforcing.models.cdit import CDiT, CDiTConfig
from arforcing.models.registry import CDIT_SIZES, size_name
from arforcing.utils.artifacts import EMA_FILE, MODEL_FILE, Artifact, CheckpointError, format_string, manifest, resolve
from arforcing.utils.digest import file_record, verify_weights
from arforcing.utils.io import atomic_save_safetensors, atomic_write_json

CONFIG_FILE = "config.json"
_PREFIXES = ("module.", "_orig_mod.")


class CheckpointMismatchError(CheckpointError):
    """Weights whose keys/shapes differ from the model; lists missing, unexpected, mis-shaped keys."""

    def __init__(self, source: str, missing: list[str], unexpected: list[str], mis_shaped: list[str]):
        self.missing, self.unexpected, self.mis_shaped = missing, unexpected, mis_shaped

        def block(title: str, items: list[str], limit: int = 25) -> str:
            more = f"\n    ... and {len(items) - limit} more" if len(items) > limit else ""
            return f"\n  {title} ({len(items)}):" + "".join(f"\n    {k}" for k in items[:limit]) + more

        parts = [block(t, i) for t, i in (("missing keys", missing), ("unexpected keys", unexpected),
                                          ("mis-shaped keys (checkpoint vs model)", mis_shaped)) if i]
        super().__init__(f"{source}: weights do not match the model:" + "".join(parts))


# ----------------------------------------------------------------------------- state dicts
def strip_prefixes(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Drop leading `module.` (DDP) / `_orig_mod.` (torch.compile) prefixes, in any combination."""
    out = {}
    for key, value in state_dict.items():
        while key.startswith(_PREFIXES):
            key = key.split(".", 1)[1]
        if key in out:
            raise CheckpointError(f"key {key!r} appears twice after stripping {_PREFIXES} prefixes")
        out[key] = value
    return out


def check_state_dict(model: nn.Module, state_dict: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise `CheckpointMismatchError` unless `state_dict` has exactly the model's keys and shapes."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state_dict.items()}
    missing = [k for k in expected if k not in got]
    unexpected = [k for k in got if k not in expected]
    mis_shaped = [f"{k}: {got[k]} vs {expected[k]}" for k in expected if k in got and got[k] != expected[k]]
    if missing or unexpected or mis_shaped:
        raise CheckpointMismatchError(source, missing, unexpected, mis_shaped)


def build_with_weights(config: CDiTConfig, state_dict: Mapping[str, torch.Tensor], source: str,
                       device: str | torch.device = "cpu", model_class: type[CDiT] = CDiT) -> CDiT:
    """A CDiT (`model_class`) holding exactly `state_dict` (checked first). Built on the meta device and
    the tensors assigned, so no time is spent on a random initialisation that is overwritten."""
    with torch.device("meta"):
        model = model_class(**config.to_dict())
    check_state_dict(model, state_dict, source)
    model.load_state_dict(state_dict, strict=True, assign=True)
    return model.to(device)


# ----------------------------------------------------------------------------- NWM import
def read_torch_checkpoint(path: str | Path, allow_unsafe_pickle: bool = False) -> Any:
    """`torch.load` a file on CPU, with `weights_only=True` unless the caller opts in."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    verify_weights(path, unrecorded=False)  # a file of the hub cache has the digest of its download
    _check_torch_container(path)
    try:
        return _torch_load(path, allow_unsafe_pickle)
    except CheckpointError:
        raise
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError, AttributeError,
            ImportError, ModuleNotFoundError, KeyError) as err:
        reason = str(err).strip().splitlines()[-1][:300] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({reason}); it may be truncated or "
                              "damaged") from err


def _check_torch_container(path: Path) -> None:
    """Refuse a file that is neither a torch.save zip archive nor a legacy torch pickle, by its first bytes."""
    with open(path, "rb") as f:
        head = f.read(4)
    if head.startswith(b"PK"):
        if not zipfile.is_zipfile(path):
            raise CheckpointError(f"{path}: a damaged or truncated zip archive (the torch.save format); the "
                                  "end-of-archive record is missing, so the file was cut short")
        return
    if head[:1] != b"\x80":  # every pickle of protocol >= 2 (torch's legacy format) starts with PROTO
        raise CheckpointError(f"{path}: not a PyTorch checkpoint (starts with {head!r}; expected a torch.save "
                              "zip archive or a legacy torch pickle)")


def _torch_load(path: Path, allow_unsafe_pickle: bool) -> Any:
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            try:  # mmap: a 12 GB NWM file (with optimizer state) is not read into memory
                return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError as err:
                if "mmap" not in str(err):
                    raise
                return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if not allow_unsafe_pickle:
            reason = str(err).strip().splitlines()[-1][:300]
            raise CheckpointError(
                f"{path}: cannot be loaded with torch.load(weights_only=True) ({reason}). It contains "
                "Python objects that only full unpickling can rebuild, and unpickling can run arbitrary "
                "code from the file. If you trust where it came from, pass allow_unsafe_pickle=True "
                "(CLI: --trust-pickle)."
            ) from err
    return torch.load(path, map_location="cpu", weights_only=False)


def _is_state_dict(obj: Any) -> bool:
    return isinstance(obj, Mapping) and bool(obj) and all(isinstance(v, torch.Tensor) for v in obj.values())


def nwm_weights(checkpoint: Any, which: str = "ema", source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """The `which` ("ema" | "model") state_dict of an NWM checkpoint dict, prefixes stripped.
    A bare state_dict (all tensors) is accepted as is."""
    if which not in ("ema", "model"):
        raise ValueError(f"which must be 'ema' or 'model', got {which!r}")
    if _is_state_dict(checkpoint):
        return strip_prefixes(checkpoint)
    if not isinstance(checkpoint, Mapping):
        raise CheckpointError(f"{source}: expected a dict with 'model'/'ema' weights, got {type(checkpoint).__name__}")
    if which not in checkpoint:
        raise CheckpointError(f"{source}: no {which!r} weights; top-level keys: {sorted(map(str, checkpoint))}")
    if not _is_state_dict(checkpoint[which]):
        raise CheckpointError(f"{source}: {which!r} is not a state_dict of tensors")
    return strip_prefixes(checkpoint[which])


def _args_dict(args: Any) -> dict:
    if isinstance(args, argparse.Namespace):
        args = vars(args)
    if not isinstance(args, Mapping):
        return {}
    out = dict(args)
    for nested in ("config", "cfg"):  # a training config stored inside the args
        if isinstance(out.get(nested), (Mapping, argparse.Namespace)):
            out = {**_args_dict(out[nested]), **out}
    return out


def _required(state_dict: Mapping[str, torch.Tensor], key: str, source: str) -> tuple[int, ...]:
    if key not in state_dict:
        raise CheckpointError(f"{source}: cannot infer the CDiT config, key {key!r} is missing")
    return tuple(state_dict[key].shape)


def infer_config(state_dict: Mapping[str, torch.Tensor], args: Any = None, source: str = "checkpoint",
                 num_heads: int | None = None) -> CDiTConfig:
    """CDiT config of NWM weights: from the training `args` where present (`model` name,
    `context_size`, `image_size` -> input_size = image_size // 8), the rest from tensor shapes.
    Head count is not visible in shapes: it comes from `num_heads`, the registered name in
    `args`, or the registered size with the same depth and width."""
    hidden, in_channels, patch, _ = _required(state_dict, "x_embedder.proj.weight", source)
    k_plus_1, n_patches, _ = _required(state_dict, "pos_embed", source)
    depth = len({key.split(".")[1] for key in state_dict if key.startswith("blocks.")})
    mlp_hidden = _required(state_dict, "blocks.0.mlp.fc1.weight", source)[0]
    out_values = _required(state_dict, "final_layer.linear.weight", source)[0]
    kw: dict[str, Any] = dict(
        input_size=int(round(n_patches**0.5)) * patch, context_size=k_plus_1 - 1, patch_size=patch,
        in_channels=in_channels, hidden_size=hidden, depth=depth, mlp_ratio=mlp_hidden / hidden,
        learn_sigma=out_values == patch * patch * 2 * in_channels,
        context_noise_embed=any(key.startswith("context_noise_embedder.") for key in state_dict),
    )
    args = _args_dict(args)
    name = args.get("model")
    if isinstance(name, str) and name in CDIT_SIZES:
        kw.update(CDIT_SIZES[name])  # a disagreement with the shapes is reported by check_state_dict
    for key in ("context_size", "in_channels", "learn_sigma"):
        if isinstance(args.get(key), (int, bool)):
            kw[key] = args[key]
    if isinstance(args.get("image_size"), int):
        kw["input_size"] = args["image_size"] // 8  # SD-VAE latents are 8x smaller than the images
    if num_heads is not None:
        kw["num_heads"] = num_heads
    if "num_heads" not in kw:
        arch = dict(depth=depth, hidden_size=hidden, patch_size=patch)
        matches = [n for n, size in CDIT_SIZES.items() if all(size[k] == v for k, v in arch.items())]
        if not matches:
            raise CheckpointError(f"{source}: {arch} matches no registered size ({sorted(CDIT_SIZES)}); "
                                  "the head count cannot be read from the weights, give num_heads")
        kw["num_heads"] = CDIT_SIZES[matches[0]]["num_heads"]
    return CDiTConfig.from_dict(kw, source=source)


def load_nwm_checkpoint(path: str | Path, which: str = "ema", *, allow_unsafe_pickle: bool = False,
                        num_heads: int | None = None, device: str | torch.device = "cpu"
                        ) -> tuple[CDiT, CDiTConfig, dict]:
    """Load an NWM checkpoint as a CDiT. Returns `(model, config, info)`; `info` holds the
    source path, which weights were taken, and `train_steps` / `epoch` when recorded."""
    ckpt = read_torch_checkpoint(path, allow_unsafe_pickle)
    state_dict = nwm_weights(ckpt, which, source=str(path))
    args = ckpt.get("args") if isinstance(ckpt, Mapping) and not _is_state_dict(ckpt) else None
    config = infer_config(state_dict, args, source=str(path), num_heads=num_heads)
    model = build_with_weights(config, state_dict, str(path), device)
    info = {"source": str(Path(path).resolve()), "weights": which}
    if isinstance(ckpt, Mapping):
        for key in ("train_steps", "epoch"):
            if isinstance(ckpt.get(key), int):
                info[key] = ckpt[key]
    return model, config, info


# ----------------------------------------------------------------------------- our format
def _tensors(obj: nn.Module | Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    state = obj.state_dict() if isinstance(obj, nn.Module) else obj
    return {k: v.detach().to("cpu").contiguous() for k, v in strip_prefixes(state).items()}


def save_model(path: str | Path, model: nn.Module | Mapping[str, torch.Tensor], config: CDiTConfig | None = None,
               ema: nn.Module | Mapping[str, torch.Tensor] | None = None, *, ema_is_model: bool = False,
               metadata: Mapping[str, Any] | None = None) -> Path:
    """Write `path/` (created) with model.safetensors, ema.safetensors (if `ema`) and config.json.

    config defaults to `model.config`. `ema_is_model=True` records that the model weights ARE
    EMA weights (e.g. an NWM import of its EMA), so `load_model(which="ema")` reads them.
    """
    path = Path(path)
    if config is None:
        config = getattr(model, "config", None)
        if not isinstance(config, CDiTConfig):
            raise ValueError("save_model needs a CDiTConfig (the model has no .config)")
    if ema is not None and ema_is_model:
        raise ValueError("pass either ema weights or ema_is_model=True, not both")
    path.mkdir(parents=True, exist_ok=True)
    with torch.device("meta"):
        template = CDiT(**config.to_dict())
    files = {}
    for file, weights in ((MODEL_FILE, model), (EMA_FILE, ema)):
        if weights is None:
            continue
        tensors = _tensors(weights)
        check_state_dict(template, tensors, f"save_model({path / file})")
        atomic_save_safetensors(path / file, tensors, metadata={"format": format_string("cdit")})
        files[file] = file_record(path / file)
    if ema is None and (path / EMA_FILE).exists():
        (path / EMA_FILE).unlink()  # a stale EMA from an earlier save must not be read back
    ema_file = EMA_FILE if ema is not None else (MODEL_FILE if ema_is_model else None)
    atomic_write_json(path / CONFIG_FILE, manifest(
        "cdit", model=size_name(config), kwargs=config.to_dict(), ema_file=ema_file, metadata=dict(metadata or {}),
        files=files))
    return path


def cdit_config(artifact: Artifact) -> CDiTConfig:
    """The CDiT architecture a `cdit` artifact's config.json records."""
    return CDiTConfig.from_dict(artifact.meta.get("kwargs"), source=f"{artifact.manifest} 'kwargs'")


def load_weights(config: CDiTConfig, file: Path, device: str | torch.device = "cpu",
                 model_class: type[CDiT] = CDiT) -> tuple[CDiT, str]:
    """A CDiT of `config` holding the weights of `file`, checked against its recorded digest first; and
    the file's SHA-256. Every reader of a CDiT for inference goes through here."""
    sha = verify_weights(file)
    return build_with_weights(config, read_safetensors(file), str(file), device, model_class), sha


def load_model(path: str | Path, which: str = "ema", device: str | torch.device = "cpu") -> tuple[CDiT, CDiTConfig]:
    """Load `(model, config)` from a directory written by `save_model` (or a file in it), a training run,
    or a hub repository `user/repo` holding one (`utils.artifacts.resolve`).
    `which="ema"` reads the EMA weights and fails if none were saved; `"model"` the raw ones."""
    artifact = resolve(path, "cdit")
    config = cdit_config(artifact)
    return load_weights(config, artifact.weights(which), device)[0], config


def read_weights(file: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a weights file, after `verify_weights` checked it against its recorded digest."""
    verify_weights(file)
    return read_safetensors(file)


def check_weights_header(config: CDiTConfig, file: str | Path) -> None:
    """Raise `CheckpointMismatchError` unless the keys and shapes in `file`'s header are `config`'s
    (reads the header only: an edited config.json that contradicts the weights is caught cheaply)."""
    with torch.device("meta"):
        template = CDiT(**config.to_dict())
    try:
        with safe_open(str(file), framework="pt") as f:
            shapes = {key: torch.empty(f.get_slice(key).get_shape(), device="meta") for key in f.keys()}
    except SafetensorError as err:
        raise CheckpointError(f"{file}: not a readable safetensors file ({err}); it is truncated or garbled") from err
    check_state_dict(template, shapes, f"{file} (against the config in {Path(file).parent / CONFIG_FILE})")


def count_safetensors_params(file: str | Path) -> int:
    """Number of values in a safetensors file, from its header only."""
    total = 0
    try:
        with safe_open(str(file), framework="pt") as f:
            for key in f.keys():
                n = 1
                for dim in f.get_slice(key).get_shape():
                    n *= dim
                total += n
    except SafetensorError as err:
        raise CheckpointError(f"{file}: not a readable safetensors file ({err}); it is truncated or garbled") from err
    return total


def read_safetensors(file: str | Path) -> dict[str, torch.Tensor]:
    """`safetensors.torch.load_file`, with an error that names the file."""
    try:
        return load_file(str(file))
    except SafetensorError as err:
        raise CheckpointError(f"{file}: not a readable safetensors file ({err}); it is truncated or garbled") from err
