"""The trainer loop: both objectives train, metrics/TensorBoard/checkpoints are written, NaN stops
the run with the last good checkpoint intact, gradient accumulation, warm-up, EMA, init from a
checkpoint. `ToyWindows` and `make_toy_run` are shared with test_resume.py / test_distributed.py.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from arforcing.config import Config, apply_overrides
from arforcing.diffusion import create_diffusion
from arforcing.models import CDiT_models
from arforcing.training.checkpoint import resolve_checkpoint
from arforcing.training.ema import EMA
from arforcing.training.logging import read_metrics
from arforcing.training.trainer import NonFiniteLossError, Trainer, lr_at

C, S, K = 3, 8, 4


class ToyWindows(torch.utils.data.Dataset):
    """Items whose randomness is a function of (seed, epoch, index): a drifting colour field.

    Frame j of item i is a constant image of value a_i + j * d_i (clipped), so the next frame is
    predictable from the context and the action; `kind` picks the parallel or AR-window layout.
    """

    def __init__(self, n=16, kind="ar_window", n_targets=3, seed=0, delay_s=0.0):
        self.n, self.kind, self.n_targets, self.seed, self.delay_s = n, kind, n_targets, seed, delay_s
        self.epoch = 0

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if self.delay_s:
            time.sleep(self.delay_s)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch * 10_007 + i)
        a = torch.rand((), generator=g) - 0.5
        d = (torch.rand((), generator=g) - 0.5) * 0.2
        if self.kind == "parallel":
            offsets = torch.randint(-3, 4, (self.n_targets,), generator=g).float()
        else:
            offsets = torch.arange(1, self.n_targets + 1).float()
        frames = lambda js: (a + js * d).clamp(-1, 1).view(-1, 1, 1, 1).expand(-1, C, S, S).clone()  # noqa: E731
        return {
            "x_cond": frames(torch.arange(-K + 1, 1).float()),
            "x_target": frames(offsets),
            "y": torch.stack([offsets * d, torch.zeros_like(offsets), torch.zeros_like(offsets)], -1),
            "rel_t": offsets / 128,
        }


def toy_config(objective="ar_forcing", steps=6, **train):
    cfg = apply_overrides(Config(), [f"objective.name={objective}"])
    if hasattr(cfg.objective, "len_traj_pred"):
        cfg.objective.len_traj_pred = 3
    cfg.optim.lr = 1e-3
    cfg.ema.decay, cfg.ema.warmup = 0.99, True
    cfg.train.max_steps, cfg.train.batch_size, cfg.train.device = steps, 4, "cpu"
    cfg.checkpoint.every, cfg.checkpoint.keep_every = 2, 0
    cfg.log.progress = False
    for key, value in train.items():
        section, name = key.split("__")
        setattr(getattr(cfg, section), name, value)
    return cfg


def toy_model(seed=0):
    return CDiT_models["CDiT-N/2"](input_size=S, context_size=K, in_channels=C,
                                   generator=torch.Generator().manual_seed(seed))


def make_toy_run(out, cfg, delay_s=0.0, model=None, **kwargs):
    windows = hasattr(cfg.objective, "len_traj_pred")  # a schedule that trains on AR windows
    data = ToyWindows(kind="ar_window" if windows else "parallel",
                      n_targets=cfg.objective.len_traj_pred if windows else 2, delay_s=delay_s)
    return Trainer(cfg, model or toy_model(), create_diffusion(""), data, out, **kwargs)


def weights(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("objective", ["parallel", "ar_forcing"])
def test_training_writes_metrics_tb_checkpoints_and_loss_falls(tmp_path, objective):
    cfg = toy_config(objective, steps=40, checkpoint__every=20, checkpoint__keep_every=20)
    trainer = make_toy_run(tmp_path, cfg)
    result = trainer.fit()
    assert result.step == 40 and result.checkpoint.name == "step_00000040"
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(1, 41))
    for r in records:
        assert {"loss", "mse", "vb", "grad_norm", "lr", "samples_per_s", "frames_per_s"} <= set(r)
        assert math.isfinite(r["loss"])
    if objective == "ar_forcing":
        assert {"loss_step_01", "loss_step_02", "loss_step_03"} <= set(records[0])
        assert records[0]["frames"] == 4 * 3
    first = sum(r["loss"] for r in records[:8]) / 8
    last = sum(r["loss"] for r in records[-8:]) / 8
    assert last < 0.8 * first, (first, last)
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    ckpts = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert ckpts == ["latest", "step_00000020", "step_00000040"]
    latest = resolve_checkpoint(tmp_path)
    assert latest.name == "step_00000040"
    for name in ("model.safetensors", "ema.safetensors", "optimizer.safetensors", "optimizer.json",
                 "rng/rank_0.safetensors", "config.yaml", "state.json"):
        assert (latest / name).is_file(), name
    state = json.loads((latest / "state.json").read_text())
    assert state["step"] == 40 and state["world_size"] == 1
    saved, live = load_file(str(latest / "model.safetensors")), weights(trainer.model)
    assert saved.keys() == live.keys() and all(torch.equal(saved[k], live[k]) for k in live)
    # evaluation tools load the EMA weights straight from a checkpoint directory
    from arforcing.models.checkpoint import load_model

    ema_model, _ = load_model(latest, which="ema")
    ema_live = weights(trainer.ema.module)
    assert all(torch.equal(v, ema_live[k]) for k, v in ema_model.state_dict().items())


def test_rerun_after_completion_is_a_no_op(tmp_path):
    cfg = toy_config("parallel", steps=2)
    make_toy_run(tmp_path, cfg).fit()
    before = (tmp_path / "metrics.jsonl").read_text()
    result = make_toy_run(tmp_path, cfg).fit()
    assert result.step == 2 and (tmp_path / "metrics.jsonl").read_text() == before


class NaNAt(torch.nn.Module):
    """Wraps a model; its output becomes NaN from forward call `at` on."""

    def __init__(self, model, at):
        super().__init__()
        self.model, self.at, self.calls = model, at, 0

    def condition(self, *args, **kwargs):
        return self.model.condition(*args, **kwargs)

    def forward(self, *args, **kwargs):
        self.calls += 1
        out = self.model(*args, **kwargs)
        return out * float("nan") if self.calls >= self.at else out


def test_nan_loss_stops_with_step_and_keeps_last_checkpoint(tmp_path):
    cfg = toy_config("parallel", steps=10)  # parallel: one forward per step, so call 5 = step 5
    model = NaNAt(toy_model(), at=5)
    trainer = make_toy_run(tmp_path, cfg, model=model)
    with pytest.raises(NonFiniteLossError, match="at step 5") as err:
        trainer.fit()
    assert "step_00000004" in str(err.value)
    latest = resolve_checkpoint(tmp_path)
    assert latest.name == "step_00000004" and not list((tmp_path / "checkpoints").glob(".tmp-*"))
    saved = load_file(str(latest / "model.safetensors"))
    live = weights(model)  # the failed step did not touch the weights
    assert saved.keys() == live.keys() and all(torch.equal(saved[k], live[k]) for k in saved)
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2, 3, 4]


def test_gradient_accumulation_matches_the_large_batch(tmp_path, test_objective):
    big = toy_config("test_regression", steps=3, train__batch_size=4)
    small = toy_config("test_regression", steps=3, train__batch_size=2, optim__grad_accum=2)
    a, b = make_toy_run(tmp_path / "a", big), make_toy_run(tmp_path / "b", small)
    a.fit(), b.fit()
    wa, wb = weights(a.model), weights(b.model)
    assert max((wa[k] - wb[k]).abs().max().item() for k in wa) <= 1e-6
    la = [r["loss"] for r in read_metrics(tmp_path / "a" / "metrics.jsonl")]
    lb = [r["loss"] for r in read_metrics(tmp_path / "b" / "metrics.jsonl")]
    assert la == pytest.approx(lb, abs=1e-6)


def test_warmup_and_constant_lr(tmp_path):
    assert [lr_at(s, 1.0, 4) for s in range(6)] == [0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    assert lr_at(0, 8e-5, 0) == 8e-5
    cfg = toy_config("parallel", steps=3, optim__warmup_steps=2)
    make_toy_run(tmp_path, cfg).fit()
    assert [r["lr"] for r in read_metrics(tmp_path / "metrics.jsonl")] == pytest.approx([5e-4, 1e-3, 1e-3])


def test_ema_update_and_warmup():
    lin = torch.nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        lin.weight.fill_(0.0)
    ema = EMA(lin, decay=0.9)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema.update(lin)
    assert torch.allclose(ema.module.weight, torch.full((1, 2), 0.1))
    warm = EMA(lin, decay=0.9999, warmup=True)
    assert warm.current_decay() == pytest.approx(0.1)  # (1 + 0) / (10 + 0)
    for _ in range(100_000):
        warm.num_updates += 1
    assert warm.current_decay() == 0.9999


def test_init_from_our_checkpoint_loads_model_and_ema(tmp_path):
    make_toy_run(tmp_path / "src", toy_config("parallel", steps=2)).fit()
    src = resolve_checkpoint(tmp_path / "src")
    from arforcing.training.build import load_init_state

    cfg = toy_config("parallel", steps=1)
    cfg.init.kind, cfg.init.path = "ours", str(tmp_path / "src")
    state = load_init_state(cfg)
    want_model, want_ema = load_file(str(src / "model.safetensors")), load_file(str(src / "ema.safetensors"))
    assert all(torch.equal(state["model"][k], want_model[k]) for k in want_model)
    assert all(torch.equal(state["ema"][k], want_ema[k]) for k in want_ema)
    trainer = make_toy_run(tmp_path / "dst", cfg, init_state=state)
    trainer.fit()
    # one step from the imported weights: the EMA moved only a little away from the imported EMA
    ema_now = weights(trainer.ema.module)
    assert any(not torch.equal(ema_now[k], want_ema[k]) for k in want_ema)
    assert max((ema_now[k] - want_ema[k]).abs().max().item() for k in want_ema) < 0.05


def test_dataset_smaller_than_a_batch_is_a_clear_error(tmp_path):
    cfg = toy_config("parallel", steps=1, train__batch_size=64)
    with pytest.raises(ValueError, match="fewer than one global batch"):
        make_toy_run(tmp_path, cfg).fit()


def test_world_size_change_on_resume_is_refused(tmp_path):
    make_toy_run(tmp_path, toy_config("parallel", steps=2)).fit()
    state_file = resolve_checkpoint(tmp_path) / "state.json"
    state = json.loads(state_file.read_text())
    state["world_size"] = 2
    state_file.write_text(json.dumps(state))
    with pytest.raises(ValueError, match="same world size"):
        make_toy_run(tmp_path, toy_config("parallel", steps=4)).fit()


def test_checkpoint_pruning_keeps_multiples(tmp_path):
    cfg = toy_config("parallel", steps=6, checkpoint__every=1, checkpoint__keep_every=4)
    make_toy_run(tmp_path, cfg).fit()
    names = sorted(p.name for p in Path(tmp_path, "checkpoints").iterdir())
    assert names == ["latest", "step_00000004", "step_00000006"]


# ----------------------------------------------------------------------------- CLI, real data
SMOKE = Path(__file__).resolve().parents[2] / "configs" / "smoke.yaml"


def write_nwm_dataset(root: Path, n_traj=3, T=30):
    """A tiny NWM-format `recon` dataset: a bright bar sliding across the image as the robot turns."""
    import numpy as np

    from arforcing.data.format import DatasetPaths, write_split, write_trajectory

    paths = DatasetPaths(root, "recon")
    names = []
    for k in range(n_traj):
        yaw = np.cumsum(np.full(T, 0.05 * (k + 1)))
        position = np.cumsum(np.stack([0.25 * np.cos(yaw), 0.25 * np.sin(yaw)], 1), 0)
        frames = np.zeros((T, 24, 32, 3), dtype=np.uint8)
        for t in range(T):
            col = int((4 * t + 7 * k) % 32)
            frames[t, :, max(col - 3, 0):col + 3] = (200, 120 + 40 * k, 60)
            frames[t, 16:] += np.uint8(40)
        name = f"traj_{k}"
        write_trajectory(paths.traj_dir(name), frames, position, yaw)
        names.append(name)
    write_split(paths.split_file("train"), names)
    return root


@pytest.mark.parametrize("objective", ["parallel", "ar_forcing"])
def test_cli_trains_on_an_nwm_format_dataset_and_resumes_by_rerunning(tmp_path, objective):
    from arforcing.cli import main

    root = write_nwm_dataset(tmp_path / "data")
    out = tmp_path / "run"
    args = ["train", "--config", str(SMOKE), "--out", str(out), f"data.root={root}", "data.datasets=[recon]",
            f"objective.name={objective}", "checkpoint.every=2", "log.progress=false", "train.batch_size=4"]
    assert main(args + ["train.max_steps=4"]) == 0
    assert [r["step"] for r in read_metrics(out / "metrics.jsonl")] == [1, 2, 3, 4]
    assert main(args + ["train.max_steps=6"]) == 0  # same command, longer: continues from step 4
    records = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in records] == list(range(1, 7))
    assert resolve_checkpoint(out).name == "step_00000006"
    assert list((out / "tb").glob("events.out.tfevents.*")) and (out / "config.yaml").is_file()
    assert records[0]["frames"] == 4 * 4  # batch 4 x (G = 4 goals | L = 4 AR steps)


def test_cli_reports_config_errors(tmp_path, capsys):
    from arforcing.cli import main

    assert main(["train", "--config", str(SMOKE), "--out", str(tmp_path), "train.seeed=1"]) == 2
    assert "unknown field train.seeed" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("objective", ["parallel", "ar_forcing"])
def test_smoke_config_learns_on_the_embedded_world(tmp_path_factory, objective):
    from arforcing.cli import main
    from arforcing.world.generate import GenerateConfig, generate

    root = tmp_path_factory.getbasetemp() / "world_smoke"
    if not (root / "datasets.yaml").is_file():
        generate(GenerateConfig(out=root, preset="smoke", progress=False))
    out = tmp_path_factory.mktemp(f"smoke_{objective}")
    assert main(["train", "--config", str(SMOKE), "--out", str(out), f"data.root={root}",
                 f"objective.name={objective}", "log.progress=false"]) == 0
    losses = [r["loss"] for r in read_metrics(out / "metrics.jsonl")]
    assert len(losses) == 40
    assert sum(losses[-8:]) / 8 < 0.5 * sum(losses[:8]) / 8


def test_init_from_an_nwm_checkpoint_uses_its_ema_for_model_and_ema(tmp_path):
    from arforcing.assemble import build_model
    from arforcing.training.build import load_init_state

    cfg = toy_config("parallel")
    cfg.model.name, cfg.model.input_size, cfg.model.in_channels = "CDiT-N/2", S, C
    raw, ema = toy_model(seed=1).state_dict(), toy_model(seed=2).state_dict()
    path = tmp_path / "nwm.pth.tar"
    torch.save({"model": {f"module.{k}": v for k, v in raw.items()}, "ema": ema, "opt": {}, "train_steps": 7}, path)
    cfg.init.kind, cfg.init.path = "nwm", str(path)
    cfg.model.context_noise_embed = True  # an option NWM lacks keeps its own (zero) init
    model = build_model(cfg)
    state = load_init_state(cfg, model)
    for part in ("model", "ema"):
        assert all(torch.equal(state[part][k], ema[k]) for k in ema)
        extra = [k for k in state[part] if k.startswith("context_noise_embedder.")]
        assert extra and all(torch.equal(state[part][k], model.state_dict()[k]) for k in extra)
    model.load_state_dict(state["model"])  # strict: every key present


def test_rank_streams_are_seeded_seed_times_world_plus_rank(tmp_path):
    from arforcing.training.distributed import DistEnv

    cfg = toy_config("parallel", train__seed=3)
    trainer = make_toy_run(tmp_path, cfg)
    trainer.setup(DistEnv(rank=1, world_size=2, local_rank=1, device=torch.device("cpu"), mode="none"))
    assert torch.equal(trainer.generators["rank"].get_state(), torch.Generator().manual_seed(3 * 2 + 1).get_state())
    assert torch.equal(trainer.generators["shared"].get_state(), torch.Generator().manual_seed(3).get_state())
    assert trainer.batches.rank == 1 and trainer.batches.world_size == 2


def test_resolve_checkpoint_keeps_a_relative_run_dir_relative(tmp_path, monkeypatch):
    """`latest` -> step dir in the caller's form, so fresh and resumed runs record the same path."""
    import os

    from arforcing.training.checkpoint import resolve_checkpoint

    monkeypatch.chdir(tmp_path)
    step = Path("run") / "checkpoints" / "step_00000005"
    step.mkdir(parents=True)
    (step / "state.json").write_text("{}")
    os.symlink("step_00000005", Path("run") / "checkpoints" / "latest")
    assert resolve_checkpoint("run") == step
    assert resolve_checkpoint(tmp_path / "run") == tmp_path / step


def test_image_log_shows_each_target_next_to_the_context_fed_back(tmp_path):
    """log.image_every: DIR/images/step_N.png on those steps only, rows = target and fed-back context."""
    import numpy as np
    from PIL import Image

    from arforcing.tokenizers.pixel import PixelTokenizer
    from arforcing.training.visuals import GAP, visual_grid

    cfg = toy_config("ar_forcing", steps=4, log__image_every=2, log__tensorboard=False)
    run = make_toy_run(tmp_path, cfg, tokenizer=PixelTokenizer())
    run.fit()
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == ["step_0000002.png", "step_0000004.png"]
    img = np.asarray(Image.open(tmp_path / "images" / "step_0000004.png"))
    L = cfg.objective.len_traj_pred
    assert img.shape[0] == 2 * (S + GAP)  # two rows: target, context fed back
    assert img.shape[1] >= (L - 1) * (S + GAP)  # one column per fed-back step
    # the grid's frames are the tokenizer's decoding of what the objective recorded, exactly
    frames = [torch.rand(C, S, S) * 2 - 1 for _ in range(2)]
    grid = visual_grid({"a": frames[:1], "b": frames[1:]}, PixelTokenizer())
    x0 = grid.shape[1] - (S + GAP)
    expect = ((frames[1].permute(1, 2, 0).numpy() + 1) / 2 * 255 + 0.5).astype(np.uint8)
    assert np.array_equal(grid[S + GAP : 2 * S + GAP, x0 : x0 + S], expect)
    with pytest.raises(ValueError, match="no frames"):
        visual_grid({"a": []})
