"""ODE regression (Self Forcing's warm start): the teacher's trajectory, the one-step regression,
the frozen teacher, the compute count and the config errors. Tiny CDiT-N/2 at 8x8 latents."""

from __future__ import annotations

import pytest
import torch

from test_self_forcing import B, C, K, S, batch, ctx, make_model, same, state  # noqa: F401 (fixture below)
from test_self_forcing import pretrained  # noqa: F401  (the module-scoped pretrained-weights fixture)
from test_trainer import ToyWindows, toy_config

from arforcing.config import ConfigError, apply_overrides, Config
from arforcing.diffusion import create_diffusion
from arforcing.assemble import build_diffusion
from arforcing.training.build import load_init_state
from arforcing.training.objectives import build_objective, objective_class
from arforcing.training.trainer import Trainer

TRAILING4 = [999, 749, 499, 249]


def ode_config(pretrained, steps=3, **overrides):
    settings = dict(init__kind="ours", init__path=str(pretrained), train__batch_size=B, log__tensorboard=False,
                    objective__teacher_chain="trailing8", checkpoint__every=steps, data__goals_per_obs=2)
    settings.update(overrides)
    return toy_config("ode_regression", steps=steps, **settings)


def built(cfg):
    model = make_model(0)
    objective = build_objective(cfg.objective)
    objective.setup(model, create_diffusion(""), torch.device("cpu"), cfg)
    return model, objective


def test_the_regressed_points_lie_on_the_teachers_ddim_trajectory(pretrained):
    cfg = ode_config(pretrained)
    _, objective = built(cfg)
    diffusion = create_diffusion("")
    g = torch.Generator().manual_seed(3)
    noise = torch.randn(B, C, S, S, generator=g)
    x_cond, y = torch.randn(B, K, C, S, S, generator=g), torch.rand(B, 3, generator=g)
    kwargs = {"cond": objective.teacher.condition(x_cond, y, torch.full((B,), 1 / 128))}
    points, end = objective.trajectory(diffusion, noise, kwargs)
    assert points.shape == (4, B, C, S, S) and torch.equal(points[0], noise)  # t = 999 is where it starts
    chain = diffusion.respaced("trailing8")
    assert chain.timestep_map.tolist() == [124, 249, 374, 499, 624, 749, 874, 999]
    # the sampler's own loop over the same chain ends at the same point
    reference = chain.ddim_sample_loop(objective.teacher, tuple(noise.shape), noise=noise, model_kwargs=kwargs)
    torch.testing.assert_close(end, reference, rtol=0, atol=0)
    # and the point at t = 749 is two DDIM steps (999 -> 874 -> 749) from the noise
    x = noise
    for i in (7, 6):
        x = chain.ddim_sample(objective.teacher, x, torch.full((B,), i), model_kwargs=kwargs)["sample"]
    torch.testing.assert_close(points[1], x, rtol=0, atol=0)


def test_the_generator_learns_the_one_step_jump_and_the_teacher_stays_frozen(pretrained):
    cfg = ode_config(pretrained)
    model, objective = built(cfg)
    teacher_before = state(objective.teacher)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    data = {k: v[:, :2] if k != "x_cond" else v for k, v in batch(seed=4, n=2).items()}
    losses = []
    for _ in range(25):
        opt.zero_grad(set_to_none=True)
        out = objective.step(model, create_diffusion(""), data, ctx(seed=5))  # the same noise and k each time
        losses.append(float(out["loss"]))
        opt.step()
    assert losses[-1] < 0.5 * losses[0], losses
    assert same(teacher_before, state(objective.teacher))
    assert all(p.grad is None for p in objective.teacher.parameters())
    assert not any(p.requires_grad for p in objective.teacher.parameters())
    assert set(out) >= {"loss", "ode_t", "frames", "samples"} | {f"ode_mse_t{t:03d}" for t in TRAILING4}


def test_forward_passes_and_config_errors(pretrained):
    cfg = ode_config(pretrained)
    fp = objective_class("ode_regression").forward_passes(cfg)
    assert (fp.grad, fp.no_grad) == (B * 2, B * 2 * 8)
    with pytest.raises(ConfigError, match=r"teacher_chain = 'trailing2'.*lacks \[749, 249\]"):
        apply_overrides(Config(), ["objective.name=ode_regression", "objective.teacher_chain=trailing2"])
    for name in ("ode_regression", "self_forcing"):  # their teachers are not sharded
        with pytest.raises(ConfigError, match=f"fsdp: objective.name = {name} supports none or ddp"):
            apply_overrides(Config(), [f"objective.name={name}", "train.distributed=fsdp"])
    with pytest.raises(ConfigError, match="objective.sampler_chain = 'bogus'"):
        apply_overrides(Config(), ["objective.name=self_forcing", "objective.sampler_chain=bogus"])
    with pytest.raises(ConfigError, match="objective.sampler_chain = 'trailing1' has 1 step"):
        apply_overrides(Config(), ["objective.name=ode_regression", "objective.teacher_chain=trailing1",
                                   "objective.sampler_chain=trailing1"])
    scratch = ode_config(pretrained, init__kind="scratch", init__path="")
    with pytest.raises(ConfigError, match="needs pretrained weights"):
        built(scratch)


def test_trains_from_the_pretrained_weights_with_the_trainer(pretrained, tmp_path):
    cfg = ode_config(pretrained, steps=2, log__image_every=2)
    model = make_model(1)
    run = Trainer(cfg, model, build_diffusion(cfg), ToyWindows(n=8, kind="parallel", n_targets=2), tmp_path,
                  init_state=load_init_state(cfg, model))
    result = run.fit()
    assert result.step == 2 and result.checkpoint is not None
    assert (tmp_path / "images" / "step_0000002.png").is_file()


def test_self_forcing_after_a_warm_start_keeps_the_pretrained_teacher(pretrained, tmp_path):
    """G from the ODE run, teacher and critic from the pretrained model (objective.teacher_init)."""
    from safetensors.torch import load_file

    from arforcing.training.checkpoint import resolve_checkpoint
    from test_self_forcing import sf_config

    warm = ode_config(pretrained, steps=2)
    model = make_model(1)
    Trainer(warm, model, build_diffusion(warm), ToyWindows(n=8, kind="parallel", n_targets=2), tmp_path / "ode",
            init_state=load_init_state(warm, model)).fit()
    cfg = sf_config(tmp_path / "ode", steps=1, objective__teacher_init=str(pretrained))
    g = make_model(2)
    state_g = load_init_state(cfg, g)
    objective = build_objective(cfg.objective)
    objective.setup(g, create_diffusion(""), torch.device("cpu"), cfg)
    ode_weights = load_file(str(resolve_checkpoint(tmp_path / "ode") / "model.safetensors"))
    assert same(state_g["model"], ode_weights)  # G's start: the warm start
    assert same(state(objective.teacher), load_file(str(pretrained / "model.safetensors")))
    assert same(state(objective.critic), state(objective.teacher))
    assert not same(ode_weights, state(objective.teacher))


def test_the_teacher_is_the_pretrained_ema(tmp_path):
    """Distinct model and EMA weights in the init run: the teacher is the EMA (the model as it is evaluated)."""
    from safetensors.torch import load_file

    from arforcing.models.checkpoint import save_model

    path = tmp_path / "with_ema"
    save_model(path, make_model(0), ema=make_model(2))
    _, objective = built(ode_config(path))
    assert same(dict(objective.teacher.state_dict()), load_file(str(path / "ema.safetensors")))
    assert not same(dict(objective.teacher.state_dict()), load_file(str(path / "model.safetensors")))
