"""Two CPU processes with gloo (DDP, and FSDP2): identical weights on both ranks, equal to a single
process with the same global batch.

Tolerance: the single-process run averages the loss over 8 items in one batch, DDP averages two
4-item gradients; the float32 sums differ in rounding only, so weights after 3 AdamW steps agree
to atol 1e-6 (observed ~1e-8). Both ranks agree bit for bit (same all-reduced gradients).
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from test_trainer import make_toy_run, toy_config  # this folder is on sys.path (pytest's rootdir-relative import)
from toys import Regression

from arforcing.training.checkpoint import resolve_checkpoint
from arforcing.training.objectives import register_objective

STEPS, PER_RANK = 3, 4
RUNS = {
    # name: (objective, distributed mode)
    "ddp_regression": ("test_regression", "ddp"),
    "ddp_ar": ("ar_forcing", "ddp"),
    "fsdp_regression": ("test_regression", "fsdp"),
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, root: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    import torch.distributed as dist

    register_objective(Regression)  # this spawned process only: the test schedule
    dist.init_process_group("gloo")  # one group for all runs: the trainer leaves a group it did not create
    try:
        for name, (objective, mode) in RUNS.items():
            cfg = toy_config(objective, steps=STEPS, train__batch_size=PER_RANK, train__distributed=mode,
                             log__tensorboard=False, checkpoint__every=STEPS)
            run = make_toy_run(Path(root) / name, cfg)
            run.fit()
            state = {k: v.full_tensor() if hasattr(v, "full_tensor") else v
                     for k, v in run.model.state_dict().items()}
            save_file({k: v.detach().contiguous() for k, v in state.items()},
                      str(Path(root) / f"{name}_rank{rank}.safetensors"))
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def two_rank_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    mp.spawn(_worker, args=(2, _free_port(), str(root)), nprocs=2, join=True)
    return root


def _single(tmp_path, objective):
    cfg = toy_config(objective, steps=STEPS, train__batch_size=2 * PER_RANK, log__tensorboard=False)
    run = make_toy_run(tmp_path, cfg)
    run.fit()
    return {k: v.detach() for k, v in run.model.state_dict().items()}


@pytest.mark.parametrize("name", ["ddp_regression", "fsdp_regression"])
def test_ranks_identical_and_match_single_process(two_rank_runs, tmp_path, name, test_objective):
    r0 = load_file(str(two_rank_runs / f"{name}_rank0.safetensors"))
    r1 = load_file(str(two_rank_runs / f"{name}_rank1.safetensors"))
    assert r0.keys() == r1.keys()
    assert all(torch.equal(r0[k], r1[k]) for k in r0), "ranks disagree"
    single = _single(tmp_path, "test_regression")
    worst = max((single[k] - r0[k]).abs().max().item() for k in single)
    moved = max((single[k] - make_toy_run(tmp_path / "init", toy_config()).model.state_dict()[k]).abs().max().item()
                for k in single)
    assert moved > 1e-4  # training did change the weights, so agreement means something
    print(f"{name}: max |single - ddp| = {worst:.3g}")
    assert worst <= 1e-6, worst
    saved = load_file(str(resolve_checkpoint(two_rank_runs / name) / "model.safetensors"))
    assert all(torch.equal(saved[k], r0[k]) for k in r0)  # the checkpoint holds the full weights


def test_ar_forcing_ranks_draw_their_own_noise_but_share_control_flow(two_rank_runs):
    r0 = load_file(str(two_rank_runs / "ddp_ar_rank0.safetensors"))
    r1 = load_file(str(two_rank_runs / "ddp_ar_rank1.safetensors"))
    assert all(torch.equal(r0[k], r1[k]) for k in r0)
    ck = resolve_checkpoint(two_rank_runs / "ddp_ar")
    g0 = load_file(str(ck / "rng" / "rank_0.safetensors"))
    g1 = load_file(str(ck / "rng" / "rank_1.safetensors"))
    assert not torch.equal(g0["gen/rank"], g1["gen/rank"])  # seed * world + rank
    assert torch.equal(g0["gen/shared"], g1["gen/shared"])
