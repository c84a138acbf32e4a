"""Self Forcing (DMD): the gradient, the three networks, the update phases, resume, DDP, the CLI,
and the few-step `renoise` sampler it is evaluated with.

Tiny CDiT-N/2 at 8x8 latents, perturbed away from the adaLN-Zero init (so every network's output
depends on its input); the "pretrained" weights are such a model saved with `save_model`.
Run as a script (`python tests/integration/test_self_forcing.py OUT PRETRAINED`), this file is the child
process that the resume test kills.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from test_trainer import ToyWindows, toy_config  # this folder is on sys.path (pytest, or this script's own dir)

from arforcing.diffusion import create_diffusion
from arforcing.models import CDiT_models
from arforcing.models.checkpoint import save_model
from arforcing.rollout import SAMPLERS, renoise_sample_loop, sample_frame
from arforcing.assemble import build_diffusion
from arforcing.training.build import load_init_state
from arforcing.training.checkpoint import resolve_checkpoint
from arforcing.training.distributed import setup_distributed
from arforcing.training.logging import read_metrics
from arforcing.training.objectives import StepContext, build_objective
from arforcing.training.objectives.dmd import dmd_gradient, dmd_loss
from arforcing.training.objectives.self_forcing import SelfForcingObjective
from arforcing.training.trainer import Trainer

B, K, C, S, L = 2, 4, 3, 8, 2
TRAILING4 = [999, 749, 499, 249]


def make_model(seed=0):
    g = torch.Generator().manual_seed(seed)
    model = CDiT_models["CDiT-N/2"](input_size=S, context_size=K, in_channels=C, generator=g)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sf_pretrained") / "model"
    save_model(path, make_model(0))
    return path


def sf_config(pretrained, steps=4, **overrides):
    settings = dict(init__kind="ours", init__path=str(pretrained), train__batch_size=B, log__tensorboard=False,
                    objective__critic_lr=1e-3, objective__generator_every=1, checkpoint__every=steps)
    settings.update(overrides)
    cfg = toy_config("self_forcing", steps=steps, **settings)
    cfg.objective.len_traj_pred = L
    return cfg


def sf_run(out, cfg, delay_s=0.0) -> Trainer:
    """A trainer whose G starts from the pretrained weights, as `arforcing train init.kind=ours` does."""
    model = make_model(1)  # different weights: G must be loaded from init, like the teacher and the critic
    data = ToyWindows(n=8, kind="ar_window", n_targets=L, delay_s=delay_s)
    return Trainer(cfg, model, build_diffusion(cfg), data, out, init_state=load_init_state(cfg, model))


def setup_objective(cfg, model=None):
    model = model or make_model(0)
    objective = build_objective(cfg.objective)
    objective.setup(model, create_diffusion(""), torch.device("cpu"), cfg)
    return model, objective


def batch(seed=1, n=L):
    g = torch.Generator().manual_seed(seed)
    return {"x_cond": torch.randn(B, K, C, S, S, generator=g), "x_target": torch.randn(B, n, C, S, S, generator=g),
            "y": torch.rand(B, n, 3, generator=g) * 2 - 1, "rel_t": torch.full((B, n), 1 / 128)}


def ctx(seed=5, shared_seed=7):
    return StepContext(generator=torch.Generator().manual_seed(seed),
                       shared_generator=torch.Generator().manual_seed(shared_seed))


def state(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


class Recorder(torch.nn.Module):
    """Wraps a model and records each call's timestep and whether gradients were enabled."""

    def __init__(self, model):
        super().__init__()
        self.model, self.calls = model, []

    def condition(self, *args, **kwargs):
        return self.model.condition(*args, **kwargs)

    def forward(self, x, t, cond):
        self.calls.append({"t": t.clone(), "grad": torch.is_grad_enabled(), "x": x.detach().clone()})
        return self.model(x, t, cond)


class ConstantScore(torch.nn.Module):
    """A stub score: predicts the same x0 (diffusion parameterization x0) for every input."""

    def __init__(self, value):
        super().__init__()
        self.value = value

    def condition(self, *args, **kwargs):
        return None  # conditions on nothing

    def forward(self, x, t, cond):
        return torch.cat([torch.full_like(x, self.value), torch.zeros_like(x)], dim=1)


# ---------------------------------------------------------------------------------- DMD math
def test_dmd_gradient_is_fake_minus_real_over_the_per_frame_normaliser():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, C, S, S, generator=g, requires_grad=True)
    real, fake = torch.randn(3, C, S, S, generator=g), torch.randn(3, C, S, S, generator=g)
    grad, normaliser = dmd_gradient(x, real, fake)
    expected_norm = (x.detach() - real).abs().mean(dim=(1, 2, 3))
    torch.testing.assert_close(normaliser, expected_norm)
    torch.testing.assert_close(grad, (fake - real) / expected_norm.view(-1, 1, 1, 1))
    dmd_loss(x, grad).backward()
    torch.testing.assert_close(x.grad, grad / x.numel())  # mean reduction: 1 / numel
    # a frame the teacher reproduces exactly has a zero normaliser: 0, not NaN
    grad0, _ = dmd_gradient(real.clone(), real, fake)
    assert torch.equal(grad0, torch.zeros_like(grad0))


def test_stub_scores_give_the_normalised_gradient_on_the_generated_frame(pretrained, monkeypatch):
    import arforcing.training.objectives.self_forcing as sf

    cfg = sf_config(pretrained, diffusion__parameterization="x0")
    model, objective = setup_objective(cfg)
    objective.teacher, objective.critic = ConstantScore(0.3), ConstantScore(-0.2)
    frames, grads = [], []

    def recording_loss(x, grad):  # the DMD loss of each frame, with a hook on the frame itself
        frames.append(x.detach().clone())
        x.register_hook(lambda g: grads.append(g.clone()))
        return dmd_loss(x, grad)

    monkeypatch.setattr(sf, "dmd_loss", recording_loss)
    objective._critic_backward = lambda *args: {"critic_loss": torch.tensor(0.0)}  # the scores are stubs
    objective._critic_update = lambda model: torch.tensor(0.0)
    diffusion = create_diffusion("", parameterization="x0")
    objective.step(model, diffusion, batch(), ctx())
    assert len(frames) == len(grads) == L
    for x, got in zip(frames, grads):
        normaliser = (x - 0.3).abs().mean(dim=(1, 2, 3)).view(-1, 1, 1, 1)
        expected = ((-0.2 - 0.3) / normaliser / x.numel() / L).expand_as(x)  # d(loss / L)/dx, mean over x
        torch.testing.assert_close(got, expected)


# ---------------------------------------------------------------------------------- the three networks
def test_critic_equal_to_teacher_gives_exactly_zero_generator_gradient_on_the_first_step(pretrained):
    model, objective = setup_objective(sf_config(pretrained))
    assert same(state(objective.critic), state(objective.teacher))
    metrics = objective.step(model, create_diffusion(""), batch(), ctx())
    assert metrics["generator_step"] == 1 and metrics["dmd_grad_abs"] == 0 and metrics["dmd_loss"] == 0
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None for g in grads) and all(torch.equal(g, torch.zeros_like(g)) for g in grads)
    assert objective.phase == 1 and all(p.grad is None for p in objective.critic.parameters())  # F stepped
    assert not same(state(objective.critic), state(objective.teacher))


def test_teacher_is_frozen_rebuilt_from_init_and_in_no_optimiser(pretrained, tmp_path):
    run = sf_run(tmp_path, sf_config(pretrained, steps=3, optim__grad_accum=2))
    run.fit()
    teacher, objective = run.objective.teacher, run.objective
    # two micro-batches per optimizer step: the critic still steps once per optimizer step
    assert objective.phase == 3
    assert {float(s["step"]) for s in objective.critic_optimizer.state.values()} == {3.0}
    on_disk = load_file(str(pretrained / "model.safetensors"))
    assert same({k: v for k, v in teacher.state_dict().items()}, on_disk)  # bytes unchanged after 3 steps
    assert not teacher.training and all(p.grad is None and not p.requires_grad for p in teacher.parameters())
    held = {id(p) for opt in (run.optimizer, objective.critic_optimizer) for g in opt.param_groups
            for p in g["params"]}
    assert not held & {id(p) for p in teacher.parameters()}
    assert {id(p) for p in objective.critic.parameters()} <= held  # the critic is trained by its own AdamW
    assert not same(state(run.model), on_disk) and not same(state(objective.critic), on_disk)


def test_one_gradient_call_per_frame_at_the_shared_exit_step(pretrained):
    cfg = sf_config(pretrained)
    cfg.objective.len_traj_pred = 3
    for shared_seed in (0, 7):  # exit steps 0 and 3 (the first and the last of trailing4)
        s = int(torch.randint(4, (1,), generator=torch.Generator().manual_seed(shared_seed)))
        inputs = []
        for rank_seed in (5, 6):  # two ranks: their own noise streams, one shared stream
            model, objective = setup_objective(cfg)
            g = Recorder(model)
            objective.step(g, create_diffusion(""), batch(n=3), ctx(seed=rank_seed, shared_seed=shared_seed))
            assert len(g.calls) == 3 * (s + 1)
            frames = [g.calls[f * (s + 1):(f + 1) * (s + 1)] for f in range(3)]
            for calls in frames:  # steps before s without gradient, step s with it
                assert [int(c["t"][0]) for c in calls] == TRAILING4[: s + 1]
                assert [c["grad"] for c in calls] == [False] * s + [True]
            inputs.append(g.calls[0]["x"])
        assert not torch.equal(inputs[0], inputs[1])  # the same s from each rank's own noise


def test_generator_updates_every_fifth_step_and_the_critic_every_step(pretrained, tmp_path):
    # weight decay 0.01 (Self Forcing's) moves G on any step that applies its optimizer, even
    # phase 0 where the DMD gradient is exactly zero: a critic-only step must leave G untouched
    cfg = sf_config(pretrained, steps=7, objective__generator_every=5, optim__weight_decay=0.01)
    run = sf_run(tmp_path, cfg)
    run.setup(setup_distributed("none", "cpu"))
    g_changed, f_changed = [], []
    for _ in range(7):
        g0, f0 = state(run.model), state(run.objective.critic)
        metrics = run.train_step()
        g_changed.append(not same(g0, state(run.model)))
        f_changed.append(not same(f0, state(run.objective.critic)))
        assert metrics["generator_step"] == float((len(g_changed) - 1) % 5 == 0)
    assert g_changed == [True, False, False, False, False, True, False]
    assert all(f_changed)


def test_critic_loss_falls_with_the_generator_frozen(pretrained, tmp_path):
    # x0 parameterization: an untrained net's eps error becomes a ~150x larger x̂0 error at t = 999,
    # frames no critic fits in a few steps; with x0 prediction G's frames are O(1) and the critic
    # learns their distribution (what it is for)
    cfg = sf_config(pretrained, steps=24, optim__lr=0.0, objective__generator_every=10**6,
                    diffusion__parameterization="x0",
                    objective__critic_lr=3e-3, objective__critic_betas=[0.9, 0.999])
    run = sf_run(tmp_path, cfg)
    run.fit()
    losses = [r["critic_loss"] for r in read_metrics(tmp_path / "metrics.jsonl")]
    first, last = sum(losses[:6]) / 6, sum(losses[-6:]) / 6
    assert last < 0.8 * first, (first, last)
    assert same(state(run.model), load_file(str(pretrained / "model.safetensors")))  # G never moved


def test_forward_passes_count_every_generator_teacher_and_critic_forward(pretrained):
    cfg = sf_config(pretrained, objective__generator_every=5)
    count = SelfForcingObjective.forward_passes(cfg)
    frames = B * L
    # G: (1 + 2 + 3 + 4) / 4 = 2.5 steps per frame, 1/5 of them with gradient; critic training: 1 per frame
    # with gradient; teacher + critic scores: 2 per frame on 1/5 of the steps
    assert count.grad == pytest.approx(frames * (1 + 0.2))
    assert count.no_grad == pytest.approx(frames * (2.5 - 0.2 + 2 * 0.2))
    # the counted calls of one generator step and one critic-only step at the exit step drawn
    model, objective = setup_objective(cfg)
    g, teacher, critic = Recorder(model), Recorder(objective.teacher), Recorder(objective.critic)
    objective.teacher, objective.critic = teacher, critic
    s = int(torch.randint(4, (1,), generator=torch.Generator().manual_seed(7)))
    objective.step(g, create_diffusion(""), batch(), ctx())  # phase 0: a generator step
    assert (len(g.calls), len(teacher.calls), len(critic.calls)) == (L * (s + 1), L, 2 * L)
    assert sum(c["grad"] for c in g.calls + teacher.calls + critic.calls) == 2 * L  # G's exit + F's training


def test_config_errors_name_the_field(pretrained):
    from arforcing.config import ConfigError

    for override, field in (("objective.generator_every=0", "generator_every"),
                            ("objective.score_t_max=1000", "score_t_max"),
                            ("objective.sampler_chain=trailingX", "sampler_chain"),
                            ("train.distributed=fsdp", "fsdp")):
        with pytest.raises(ConfigError, match=field):
            _overrides(pretrained, override)
    cfg = sf_config(pretrained, init__kind="scratch", init__path="")
    with pytest.raises(ConfigError, match="init.kind"):
        setup_objective(cfg)


def _overrides(pretrained, *extra):
    from arforcing.config import Config, apply_overrides

    return apply_overrides(Config(), ["objective.name=self_forcing", "init.kind=ours", f"init.path={pretrained}",
                                      *extra])


def test_the_configs_parse(pretrained):
    from arforcing.config import load_config

    world = load_config("configs/world/self_forcing.yaml", [f"init.path={pretrained}"])
    paper = load_config("configs/paper/self_forcing.yaml")
    for cfg in (world, paper):
        assert cfg.objective.name == "self_forcing" and cfg.objective.sampler_chain == "trailing4"
    assert paper.model.name == "CDiT-XL/2" and paper.init.kind == "nwm"
    assert paper.optim.lr == 2e-6 and paper.objective.critic_lr == 4e-7 and paper.optim.betas == [0.0, 0.999]


# ---------------------------------------------------------------------------------- resume and DDP
def resume_config(pretrained, steps):
    # generator_every 2: the kill point (step 3) falls between a generator and a critic-only step
    return sf_config(pretrained, steps=steps, objective__generator_every=2, checkpoint__every=3,
                     optim__weight_decay=0.01)


def checkpoint_tensors(run_dir):
    latest = resolve_checkpoint(run_dir)
    return {name: load_file(str(latest / name)) for name in
            ("model.safetensors", "ema.safetensors", "optimizer.safetensors", "objective.safetensors",
             "rng/rank_0.safetensors")}


@pytest.mark.slow  # a child process (tens of seconds of imports on a loaded 2-core machine)
def test_seven_steps_equal_three_then_sigkill_then_resume_then_four_bitwise(pretrained, tmp_path):
    sf_run(tmp_path / "ref", resume_config(pretrained, 7)).fit()
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(Path(__file__).resolve().parents[2]),
                                                                   os.environ.get("PYTHONPATH")])))
    child = subprocess.Popen([sys.executable, __file__, str(out), str(pretrained)], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    metrics, killed = out / "metrics.jsonl", False
    deadline = time.time() + 300
    while time.time() < deadline and child.poll() is None:
        if metrics.is_file():
            steps = [json.loads(line)["step"] for line in metrics.read_text().splitlines() if line.endswith("}")]
            if steps and steps[-1] >= 4:  # step 4 runs after the step-3 checkpoint is complete
                os.kill(child.pid, signal.SIGKILL)
                killed = True
                break
        time.sleep(0.005)
    child.wait(timeout=60)
    assert killed, f"child never reached step 4: {child.stderr.read().decode()[-2000:]}"
    assert json.loads((resolve_checkpoint(out) / "state.json").read_text())["step"] == 3
    sf_run(out, resume_config(pretrained, 7)).fit()
    a, b = checkpoint_tensors(tmp_path / "ref"), checkpoint_tensors(out)
    for name in a:
        keys = [k for k in a[name] if not k.startswith("torch_")]  # the process-global RNG: not drawn from
        assert keys and set(keys) <= set(b[name])
        for key in keys:
            assert torch.equal(a[name][key], b[name][key]), f"{name}:{key}"
    objective = a["objective.safetensors"]
    assert int(objective["phase"]) == 7 and any(k.startswith("critic_optimizer/") for k in objective)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, root: str, pretrained: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    cfg = sf_config(Path(pretrained), steps=3, objective__generator_every=2, train__distributed="ddp")
    run = sf_run(Path(root) / "run", cfg)
    run.fit()
    tensors = {f"g/{k}": v for k, v in run.model.state_dict().items()}
    tensors.update({f"objective/{k}": v for k, v in run.objective.state_dict().items()})
    save_file({k: v.detach().contiguous() for k, v in tensors.items()}, str(Path(root) / f"rank{rank}.safetensors"))


@pytest.mark.slow  # two spawned processes
def test_ddp_two_gloo_ranks_end_identical(pretrained, tmp_path):
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path), str(pretrained)), nprocs=2, join=True)
    r0, r1 = (load_file(str(tmp_path / f"rank{r}.safetensors")) for r in (0, 1))
    assert r0.keys() == r1.keys() and any(k.startswith("objective/critic/") for k in r0)
    assert all(torch.equal(r0[k], r1[k]) for k in r0), [k for k in r0 if not torch.equal(r0[k], r1[k])][:5]
    on_disk = load_file(str(pretrained / "model.safetensors"))
    assert not all(torch.equal(r0[f"objective/critic/{k}"], v) for k, v in on_disk.items())  # F trained
    assert not all(torch.equal(r0[f"g/{k}"], v) for k, v in on_disk.items())  # and G
    ck = resolve_checkpoint(tmp_path / "run")
    g0, g1 = (load_file(str(ck / "rng" / f"rank_{r}.safetensors")) for r in (0, 1))
    assert not torch.equal(g0["gen/rank"], g1["gen/rank"])  # own noise: the critic's all-reduce mattered


# ---------------------------------------------------------------------------------- the command line
SMOKE = ["--config", "configs/smoke.yaml", "train.batch_size=2", "log.progress=false", "log.tensorboard=false"]



@pytest.mark.slow  # three short training runs and an evaluation through the CLI
def test_cli_trains_from_a_pretrained_run_resumes_bitwise_and_evaluates_with_renoise(smoke_world, tmp_path):
    from arforcing.cli import main

    data = f"data.root={smoke_world}"
    pre = tmp_path / "pretrained"
    assert main(["train", "--out", str(pre), *SMOKE, data, "objective.name=parallel", "train.max_steps=2"]) == 0
    common = [*SMOKE, data, "objective.name=self_forcing", "init.kind=ours", f"init.path={pre}",
              "objective.len_traj_pred=2", "objective.generator_every=2", "checkpoint.every=2"]
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert main(["train", "--out", str(straight), *common, "train.max_steps=4"]) == 0
    assert main(["train", "--out", str(split), *common, "train.max_steps=2"]) == 0
    assert main(["train", "--out", str(split), *common, "train.max_steps=4"]) == 0  # resumes at step 2
    for name in ("model.safetensors", "objective.safetensors", "optimizer.safetensors"):
        a, b = (load_file(str(run / "checkpoints" / "latest" / name)) for run in (straight, split))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    assert int(load_file(str(split / "checkpoints" / "latest" / "objective.safetensors"))["phase"]) == 4
    records = read_metrics(split / "metrics.jsonl")
    assert [r["generator_step"] for r in records] == [1.0, 0.0, 1.0, 0.0]
    assert {"dmd_loss", "x0_gen_std", "x0_real_std", "x0_fake_std"} <= set(records[2])

    out = tmp_path / "eval"
    assert main(["eval", "visual", "--checkpoint", str(split), "--data", str(smoke_world), "--dataset",
                 "world_office", "--mode", "rollout", "--horizons", "1", "--metrics", "psnr", "--max-samples", "2",
                 "--index", "generate", "--sampler", "renoise", "--steps", "trailing4", "--baselines", "none",
                 "--no-progress", "--out", str(out)]) == 0
    result = json.loads(next(out.glob("visual_*.json")).read_text())
    assert result["models"]["model"]["objective"] == "self_forcing"
    assert result["sampler_timesteps"] == TRAILING4


# ---------------------------------------------------------------------------------- the renoise sampler
class ZeroEps(torch.nn.Module):
    """eps = 0 (and zero variance values): x̂0 = x_t / sqrt(abar_t); records each call."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def condition(self, *args, **kwargs):
        return None  # conditions on nothing

    def forward(self, x, t, cond):
        self.calls.append((x.clone(), t.clone()))
        return torch.zeros(x.shape[0], 2 * x.shape[1], *x.shape[2:])


def test_renoise_sampler_predicts_x0_and_renoises_with_fresh_noise_to_the_next_step():
    diffusion = create_diffusion("")
    chain = diffusion.respaced("trailing4")
    model = ZeroEps()
    x_cond, y, rel = torch.zeros(B, K, C, S, S), torch.zeros(B, 3), torch.zeros(B)
    out = sample_frame(model, chain, x_cond, y, rel, sampler="renoise", generator=torch.Generator().manual_seed(3))
    assert [int(t[0]) for _, t in model.calls] == TRAILING4  # the model sees original timesteps
    g = torch.Generator().manual_seed(3)
    abar = diffusion.alphas_cumprod.float()
    x = torch.randn(B, C, S, S, generator=g)
    for k, (seen, t) in enumerate(model.calls):
        torch.testing.assert_close(seen, x)
        x0 = x / abar[TRAILING4[k]].sqrt()
        if k + 1 < len(TRAILING4):
            nxt = abar[TRAILING4[k + 1]]
            x = nxt.sqrt() * x0 + (1 - nxt).sqrt() * torch.randn(B, C, S, S, generator=g)
    torch.testing.assert_close(out, x0)
    with pytest.raises(ValueError, match="stop"):
        renoise_sample_loop(chain, model, x, model_kwargs={}, generator=None, stop=4)


def test_renoise_is_a_sampler_of_every_evaluation_and_planning_command():
    from arforcing.cli import build_parser
    from arforcing.commands._eval_plan import SAMPLER_CHOICES

    assert SAMPLER_CHOICES == SAMPLERS and "renoise" in SAMPLERS
    common = ["--checkpoint", "c", "--data", "d", "--dataset", "n", "--out", "o", "--sampler", "renoise"]
    parser = build_parser()
    for command in ("visual", "plan", "closed-loop"):
        assert parser.parse_args(["eval", command, *common]).sampler == "renoise"


if __name__ == "__main__":
    torch.set_num_threads(1)  # as the test process (tests/conftest.py): same kernels, same bits
    sf_run(Path(sys.argv[1]), resume_config(Path(sys.argv[2]), 7), delay_s=0.2).fit()


def test_image_log_puts_the_generator_frame_next_to_the_teacher_and_critic_x0(pretrained, tmp_path):
    import numpy as np
    from PIL import Image

    from arforcing.training.visuals import GAP

    cfg = sf_config(pretrained, steps=2, log__image_every=1)
    run = sf_run(tmp_path, cfg)
    visuals = {}
    original = run.train_step

    def capture():  # what the objective showed on the logged step
        out = original()
        visuals.update({k: len(v) for k, v in (run.ctx.visuals or {}).items()})
        return out

    run.train_step = capture
    run.fit()
    assert visuals == {"generator frame": L, "teacher x0 (real score)": L, "critic x0 (fake score)": L,
                       "target": L}
    img = np.asarray(Image.open(tmp_path / "images" / "step_0000002.png"))
    assert img.shape[0] == 4 * (S + GAP)


def test_teacher_and_critic_start_from_the_pretrained_ema(tmp_path):
    """A run with distinct model and EMA weights: G starts from the model, the teacher and critic from the EMA."""
    path = tmp_path / "with_ema"
    save_model(path, make_model(0), ema=make_model(2))
    cfg = sf_config(path, steps=1)
    _, objective = setup_objective(cfg)
    ema = load_file(str(path / "ema.safetensors"))
    assert same(dict(objective.teacher.state_dict()), ema) and same(dict(objective.critic.state_dict()), ema)
    assert not same(dict(objective.teacher.state_dict()), load_file(str(path / "model.safetensors")))
