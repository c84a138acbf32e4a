"""Training checkpoints: everything needed to continue a run bit for bit.

Layout under `DIR/checkpoints/`:

    step_00001000/            one complete checkpoint (written as .tmp-step_00001000, then renamed)
        model.safetensors     full (unsharded) float32 state dict of the model
        ema.safetensors       the same for the EMA copy
        config.json           CDiT architecture (arforcing.models.checkpoint format), so
                              `load_model(step_dir)` loads the EMA weights for evaluation
        optimizer.safetensors optimizer tensors, keys "state/<param fqn>/<name>"
        optimizer.json        optimizer param_groups and non-tensor state
        objective.safetensors objective-owned tensors (only when the objective has state)
        rng/rank_<r>.safetensors  every RNG state of rank r (its generators, torch CPU and CUDA)
        config.yaml           the resolved config of the run
        state.json            the manifest ("format": "arforcing.checkpoint/1"; `utils.artifacts`): step,
                              epoch, position in the epoch, EMA update count, world size, the SHA-256
                              and size of every other file ("files"), written last
    latest -> step_00001000   symlink, replaced atomically after a checkpoint is complete

A checkpoint directory only gets its final name once every file is on disk, and `latest` is only
moved afterwards, so a run killed at any instant (SIGKILL included) leaves the previous checkpoint
readable. Reading a checkpoint first checks every file against the digests in state.json (one
extra read), so flipped bits or a truncated file are reported by name instead of being trained on.
Numbered checkpoints at multiples of `keep_every` are kept; the others are removed once a
newer one is complete.
"""

from __future__ import annotations

import errno
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from arforcing.utils.artifacts import (
    CheckpointError, complete_checkpoints, manifest, read_json, read_state, resolve_checkpoint, step_dir_name,
)
from arforcing.utils.digest import CHECKPOINT_HINT, DigestRecord, file_record, verify_weights
from arforcing.utils.io import DiskFullError, atomic_save_safetensors, atomic_write_json, atomic_write_text

def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    atomic_save_safetensors(path, {k: v.detach().contiguous().cpu() for k, v in tensors.items()})


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file missing: {path}")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{path}: not a readable safetensors file ({err}); it is truncated or "
                              "garbled") from err


def file_digests(ckpt_dir: Path) -> dict[str, dict[str, Any]]:
    """{relative path: {"sha256", "bytes"}} of every file of a checkpoint except state.json."""
    out = {}
    for path in sorted(p for p in ckpt_dir.rglob("*") if p.is_file() and p.name != "state.json"):
        out[path.relative_to(ckpt_dir).as_posix()] = file_record(path)
    return out


def verify_checkpoint(ckpt_dir: Path, state: dict[str, Any] | None = None) -> None:
    """Check every file against the SHA-256 recorded in state.json (`verify_weights`, which names the
    file); a listed file that is missing raises CheckpointError.

    Checkpoints written before digests were recorded (no "files" in state.json) pass unchecked.
    """
    state = read_state(ckpt_dir) if state is None else state
    manifest = ckpt_dir / "state.json"
    for rel, want in (state.get("files") or {}).items():
        path = ckpt_dir / rel
        if not path.is_file():
            raise CheckpointError(f"{path}: listed in {manifest} but missing")
        verify_weights(path, DigestRecord(manifest, sha256=want.get("sha256"), bytes=want.get("bytes"),
                                          hint=CHECKPOINT_HINT))


def find_resume_checkpoint(ckpt_root: Path) -> Path | None:
    """The checkpoint to resume from, or None for a fresh run."""
    try:
        return resolve_checkpoint(ckpt_root)
    except FileNotFoundError:
        return None


def rng_state(generators: dict[str, torch.Generator]) -> dict[str, torch.Tensor]:
    state = {f"gen/{name}": g.get_state() for name, g in generators.items()}
    state["torch_cpu"] = torch.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["torch_cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(generators: dict[str, torch.Generator], state: dict[str, torch.Tensor], source: Path) -> None:
    for name, g in generators.items():
        key = f"gen/{name}"
        if key not in state:
            raise ValueError(f"{source}: no RNG state {key!r} (has {sorted(state)})")
        g.set_state(state[key])
    torch.set_rng_state(state["torch_cpu"])
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["torch_cuda"])


def flatten_optimizer_state(osd: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an FQN-keyed optimizer state dict into tensors and JSON."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for fqn, entries in osd["state"].items():
        for name, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state/{fqn}/{name}"] = value
            else:
                scalars.setdefault(fqn, {})[name] = value
    return tensors, {"param_groups": osd["param_groups"], "scalars": scalars}


def unflatten_optimizer_state(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[str, dict[str, Any]] = {}
    for key, value in tensors.items():
        _, rest = key.split("/", 1)
        fqn, name = rest.rsplit("/", 1)
        state.setdefault(fqn, {})[name] = value
    for fqn, entries in meta["scalars"].items():
        state.setdefault(fqn, {}).update(entries)
    groups = [dict(g, betas=tuple(g["betas"])) if "betas" in g else g for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


def write_checkpoint_files(tmp_dir: Path, payload: dict[str, Any]) -> None:
    """Rank 0: write model, EMA, optimizer, objective and config files into `tmp_dir`.

    A failed write (a full disk) removes `tmp_dir`, so no half checkpoint is left behind."""
    with _removed_on_failure(tmp_dir):
        _write_checkpoint_files(tmp_dir, payload)


@contextmanager
def _removed_on_failure(tmp_dir: Path) -> Iterator[None]:
    try:
        yield
    except BaseException as err:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        if isinstance(err, OSError) and err.errno == errno.ENOSPC and not isinstance(err, DiskFullError):
            raise DiskFullError(errno.ENOSPC, f"disk full while writing the checkpoint {tmp_dir} (removed); free "
                                "space and re-run to resume from the previous checkpoint") from err
        raise


def _write_checkpoint_files(tmp_dir: Path, payload: dict[str, Any]) -> None:
    from arforcing.models import CDiTConfig
    from arforcing.models.checkpoint import save_model

    if isinstance(payload.get("model_config"), CDiTConfig):
        save_model(tmp_dir, payload["model"], payload["model_config"], ema=payload["ema"],
                   metadata={"step": payload["step"]})
    else:  # a model that is not a CDiT (tests, future architectures): plain weights
        save_tensors(tmp_dir / "model.safetensors", payload["model"])
        save_tensors(tmp_dir / "ema.safetensors", payload["ema"])
    opt_tensors, opt_meta = flatten_optimizer_state(payload["optimizer"])
    save_tensors(tmp_dir / "optimizer.safetensors", opt_tensors)
    atomic_write_json(tmp_dir / "optimizer.json", opt_meta)
    if payload.get("objective"):
        save_tensors(tmp_dir / "objective.safetensors", payload["objective"])
    atomic_write_text(tmp_dir / "config.yaml", payload["config_yaml"])


def write_rng(tmp_dir: Path, rank: int, state: dict[str, torch.Tensor]) -> None:
    with _removed_on_failure(tmp_dir):
        save_tensors(tmp_dir / "rng" / f"rank_{rank}.safetensors", state)


def tmp_dir_for(ckpt_root: Path, step: int) -> Path:
    return ckpt_root / f".tmp-{step_dir_name(step)}"


def finalize_checkpoint(ckpt_root: Path, step: int, state: dict[str, Any], keep_every: int) -> Path:
    """Rank 0, after every rank wrote its files: state.json last, rename, move `latest`, prune."""
    tmp = tmp_dir_for(ckpt_root, step)
    with _removed_on_failure(tmp):
        atomic_write_json(tmp / "state.json", {**state, **manifest("checkpoint"), "files": file_digests(tmp)})
    final = ckpt_root / step_dir_name(step)
    if final.exists():  # left by a run killed after the rename but before `latest` moved
        shutil.rmtree(final)
    os.replace(tmp, final)
    link_tmp = ckpt_root / ".latest.tmp"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    os.symlink(final.name, link_tmp)
    os.replace(link_tmp, ckpt_root / "latest")
    for old_step, old_dir in complete_checkpoints(ckpt_root):
        if old_step != step and not (keep_every > 0 and old_step % keep_every == 0):
            shutil.rmtree(old_dir)
    return final


def clean_partial(ckpt_root: Path) -> None:
    """Remove half-written checkpoint directories left by a killed run."""
    if ckpt_root.is_dir():
        for entry in ckpt_root.glob(".tmp-step_*"):
            shutil.rmtree(entry, ignore_errors=True)


def read_checkpoint(ckpt_dir: Path) -> dict[str, Any]:
    """Everything but the RNG files (each rank reads its own with `read_rng`), digests verified."""
    state = read_state(ckpt_dir)
    verify_checkpoint(ckpt_dir, state)
    out = {
        "state": state,
        "model": load_tensors(ckpt_dir / "model.safetensors"),
        "ema": load_tensors(ckpt_dir / "ema.safetensors"),
        "optimizer": unflatten_optimizer_state(
            load_tensors(ckpt_dir / "optimizer.safetensors"),
            read_json(ckpt_dir / "optimizer.json"),
        ),
        "objective": {},
    }
    if (ckpt_dir / "objective.safetensors").is_file():
        out["objective"] = load_tensors(ckpt_dir / "objective.safetensors")
    return out


def read_rng(ckpt_dir: Path, rank: int) -> dict[str, torch.Tensor]:
    return load_tensors(ckpt_dir / "rng" / f"rank_{rank}.safetensors")
