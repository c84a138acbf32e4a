"""Process-group setup and model wrapping for torchrun: DDP (gloo on CPU, nccl on CUDA) or FSDP2.

`torchrun --nproc_per_node N -m arforcing train ...` sets RANK / WORLD_SIZE / LOCAL_RANK /
MASTER_ADDR / MASTER_PORT; a plain `arforcing train` runs single-process without a process group.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP


@dataclass
class DistEnv:
    """Where this process sits: rank, world size, its device and the wrapping mode."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    mode: str  # none | ddp | fsdp
    owns_group: bool = False  # True when setup created the process group (so cleanup destroys it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.mode != "none":
            dist.barrier()


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("train.device = 'cuda' but no CUDA device is available")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    if name != "cpu":
        raise ValueError(f"train.device = {name!r}: expected auto, cpu or cuda")
    return torch.device("cpu")


def setup_distributed(mode: str, device: str) -> DistEnv:
    """Read torchrun's environment, pick the device and initialise the process group if needed."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    if mode == "auto":
        mode = "ddp" if world > 1 else "none"
    if mode == "none" and world > 1:
        raise ValueError(f"train.distributed = 'none' but WORLD_SIZE = {world}: use ddp or fsdp under torchrun")
    dev = resolve_device(device, local_rank)
    owns = False
    if mode != "none" and not dist.is_initialized():
        if "MASTER_ADDR" not in os.environ:
            raise ValueError(
                f"train.distributed = {mode!r} needs a torchrun launch (MASTER_ADDR/RANK/WORLD_SIZE unset); "
                "e.g. torchrun --nproc_per_node 2 -m arforcing train ..."
            )
        kwargs = {"device_id": dev} if dev.type == "cuda" else {}
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo", **kwargs)
        owns = True
    if mode != "none":
        rank, world = dist.get_rank(), dist.get_world_size()
    return DistEnv(rank=rank, world_size=world, local_rank=local_rank, device=dev, mode=mode, owns_group=owns)


def cleanup(env: DistEnv) -> None:
    if env.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def shard_fsdp(module: torch.nn.Module) -> torch.nn.Module:
    """FSDP2: shard each transformer block, then the root (parameters become DTensors in place).

    `condition` (the CDiT's embedding of the context, action and rel_t, called before its forward)
    is registered as a forward method: it runs with the root's parameters gathered, like forward.
    """
    from torch.distributed.fsdp import fully_shard, register_fsdp_forward_method

    for block in getattr(module, "blocks", []):
        fully_shard(block)
    fully_shard(module)
    if callable(getattr(module, "condition", None)):
        register_fsdp_forward_method(module, "condition")
    return module


def wrap_model(model: torch.nn.Module, env: DistEnv) -> torch.nn.Module:
    """The module the objective calls: the model itself, DDP(model) or the FSDP2-sharded model."""
    if env.mode == "none":
        return model
    if env.mode == "ddp":
        ids = [env.device.index] if env.device.type == "cuda" else None
        return DDP(model, device_ids=ids)
    if env.mode == "fsdp":
        return shard_fsdp(model)
    raise ValueError(f"train.distributed = {env.mode!r}: expected none, ddp or fsdp")


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if isinstance(model, DDP) else model


@contextmanager
def grad_sync(model: torch.nn.Module, enabled: bool) -> Iterator[None]:
    """Wrap a forward+backward: with `enabled` False gradients accumulate locally, unreduced."""
    if enabled:
        yield
    elif isinstance(model, DDP):
        with model.no_sync():
            yield
    elif hasattr(model, "set_requires_gradient_sync"):  # FSDP2 module
        model.set_requires_gradient_sync(False)
        try:
            yield
        finally:
            model.set_requires_gradient_sync(True)
    else:
        yield


def all_reduce_metrics(metrics: dict[str, torch.Tensor], env: DistEnv) -> dict[str, float]:
    """Average scalars over ranks (`frames`/`samples` are summed); one collective for all of them."""
    keys = sorted(metrics)
    values = torch.stack([metrics[k].detach().float().reshape(()) for k in keys]).to(env.device)
    if env.mode != "none":
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    out = {}
    for k, v in zip(keys, values.tolist()):
        out[k] = v if k in ("frames", "samples") else v / env.world_size
    return out
