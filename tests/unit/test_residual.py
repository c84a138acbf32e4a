"""CDiT `x0_residual` (x0 = last context frame + net): model, checkpoints, trainer build, rollout, eval plumbing."""

from __future__ import annotations

import json

import pytest
import torch
from toys import predict

from arforcing.config import Config, ConfigError, load_config
from arforcing.training.objectives.ar_forcing import ARForcingConfig
from arforcing.diffusion import MeanType, create_diffusion
from arforcing.models import CDiT_models, CDiTConfig, size_name
from arforcing.models.checkpoint import load_model, save_model
from arforcing.rollout import predict_time, rollout
from arforcing.assemble import build_diffusion, build_model
from arforcing.training.objectives import StepContext, build_objective

K, C, S = 4, 3, 8  # context frames, channels, latent size


def fresh(x0_residual=True, learn_sigma=False, seed=0):
    return CDiT_models["CDiT-N/2"](input_size=S, context_size=K, in_channels=C, learn_sigma=learn_sigma,
                                   x0_residual=x0_residual, generator=torch.Generator().manual_seed(seed)).eval()


def randomised(x0_residual=True, learn_sigma=True, seed=0):
    """Every tensor random (a fresh model's output is exactly the residual base)."""
    model = fresh(x0_residual, learn_sigma, seed)
    g = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (p.shape[-1] ** -0.5 if p.ndim > 1 else 0.1))
    return model


def inputs(batch=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return dict(x=torch.randn(batch, C, S, S, generator=g), t=torch.randint(0, 1000, (batch,), generator=g),
                y=torch.rand(batch, 3, generator=g) * 2 - 1, x_cond=torch.rand(batch, K, C, S, S, generator=g) * 2 - 1,
                rel_t=torch.full((batch,), 1 / 128))


# ------------------------------------------------------------------------------------- model
@pytest.mark.parametrize("learn_sigma", [False, True])
def test_fresh_residual_model_outputs_the_last_context_frame(learn_sigma):
    inp = inputs()
    with torch.no_grad():
        out = predict(fresh(learn_sigma=learn_sigma), **inp)
    assert out.shape == (2, 2 * C if learn_sigma else C, S, S)
    assert torch.equal(out[:, :C], inp["x_cond"][:, -1])
    assert torch.equal(out[:, C:], torch.zeros_like(out[:, C:]))  # variance values untouched


def test_residual_adds_the_last_frame_to_the_plain_output_only():
    inp = inputs()
    res, plain = randomised(True), randomised(False)
    plain.load_state_dict(res.state_dict(), strict=True)
    with torch.no_grad():
        a, b = predict(res, **inp), predict(plain, **inp)
    assert not torch.equal(a[:, :C], inp["x_cond"][:, -1])  # the network part is not zero here
    torch.testing.assert_close(a[:, :C], b[:, :C] + inp["x_cond"][:, -1], atol=0, rtol=0)
    assert torch.equal(a[:, C:], b[:, C:])


def test_last_frame_with_x_cond_replaces_the_residual_base():
    """A context frame seen with context noise conditions the model; its clean version is the residual base."""
    inp = inputs()
    res, plain = randomised(True, learn_sigma=False), randomised(False, learn_sigma=False)
    plain.load_state_dict(res.state_dict(), strict=True)
    base = torch.rand(2, C, S, S, generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        a, b = predict(res, **inp, last_frame=base), predict(plain, **inp)
    torch.testing.assert_close(a, b + base, atol=0, rtol=0)


def test_conditioning_holds_the_residual_base():
    model, inp = fresh(), inputs()
    cond = model.condition(inp["x_cond"], inp["y"], inp["rel_t"])
    assert torch.equal(cond.last_frame, inp["x_cond"][:, -1])  # by default the last context frame
    assert fresh(x0_residual=False).condition(inp["x_cond"], inp["y"], inp["rel_t"]).last_frame is None


def test_last_frame_errors():
    model, inp = fresh(), inputs()
    with pytest.raises(ValueError, match=r"last_frame \(the frame the x0 residual is added to\) must have shape "
                                         r"\(2, 3, 8, 8\), got shape \(2, 1, 8, 8\)"):
        model.condition(inp["x_cond"], inp["y"], inp["rel_t"], last_frame=inp["x_cond"][:, -1, :1])
    with pytest.raises(ValueError, match="x0_residual=False"):
        fresh(x0_residual=False).condition(inp["x_cond"], inp["y"], inp["rel_t"], last_frame=inp["x_cond"][:, -1])


def test_state_dict_is_the_plain_models_and_nwm_default_is_off():
    res, plain = fresh(True, learn_sigma=True), fresh(False, learn_sigma=True)
    assert [(k, v.shape) for k, v in res.state_dict().items()] == [(k, v.shape) for k, v in plain.state_dict().items()]
    assert all(torch.equal(a, b) for a, b in zip(res.state_dict().values(), plain.state_dict().values()))
    assert CDiTConfig().x0_residual is False  # NWM's function unless asked for


def test_registry_size_m8_is_the_recipe_model():
    model = CDiT_models["CDiT-M/8"](input_size=32, in_channels=3, context_size=4, learn_sigma=False,
                                    x0_residual=True)
    assert sum(p.numel() for p in model.parameters()) == 1_121_432  # docs/RESULTS.md: 1.12 M
    assert model.x_embedder.num_patches == 16 and len(model.blocks) == 2 and model.num_heads == 4
    assert size_name(model.config) == "CDiT-M/8"


def test_save_load_round_trips_the_flag(tmp_path):
    model, inp = randomised(), inputs()
    save_model(tmp_path / "m", model, ema=model)
    raw = json.loads((tmp_path / "m" / "config.json").read_text())
    assert raw["kwargs"]["x0_residual"] is True
    loaded, config = load_model(tmp_path / "m")
    assert config.x0_residual is True and loaded.x0_residual is True
    with torch.no_grad():
        assert torch.equal(predict(loaded.eval(), **inp), predict(model, **inp))
    # a model directory written before the option existed loads as a plain model
    del raw["kwargs"]["x0_residual"]
    (tmp_path / "m" / "config.json").write_text(json.dumps(raw))
    assert load_model(tmp_path / "m")[1].x0_residual is False


# ------------------------------------------------------------------------------------- trainer build
def _cfg(parameterization):
    cfg = Config()
    cfg.model.name, cfg.model.input_size, cfg.model.in_channels = "CDiT-N/2", S, C
    cfg.model.learn_sigma, cfg.model.x0_residual = False, True
    cfg.diffusion.parameterization = parameterization
    return cfg


@pytest.mark.parametrize("parameterization", ["eps", "v"])
def test_build_refuses_residual_without_x0(parameterization):
    for build in (build_model, build_diffusion):
        with pytest.raises(ConfigError, match=rf"model.x0_residual.*diffusion.parameterization.*'{parameterization}'"):
            build(_cfg(parameterization))


def test_build_residual_x0_and_recipe_config():
    model = build_model(_cfg("x0"))
    assert model.x0_residual is True
    assert build_diffusion(_cfg("x0")).mean_type is MeanType.START_X
    cfg = load_config("configs/world/recipe.yaml")
    assert (cfg.model.name, cfg.model.x0_residual, cfg.diffusion.parameterization) == ("CDiT-N/4", False, "x0")
    assert (cfg.data.min_goal, cfg.data.max_goal, cfg.data.goals_per_obs, cfg.train.batch_size,
            cfg.train.max_steps) == (1, 1, 1, 32, 2400)


@pytest.mark.parametrize("source", ["x0_same_t", "x0_capped_t", "sampler"])
def test_ar_forcing_trains_a_residual_model(source):
    """Every context-update source calls the model with x_cond (so the residual base is known)."""
    model = randomised(learn_sigma=False).train()
    g = torch.Generator().manual_seed(3)
    batch = {"x_cond": torch.rand(2, K, C, S, S, generator=g) * 2 - 1,
             "x_target": torch.rand(2, 3, C, S, S, generator=g) * 2 - 1,
             "y": torch.rand(2, 3, 3, generator=g), "rel_t": torch.full((2, 3), 1 / 128)}
    obj = build_objective(ARForcingConfig(len_traj_pred=3, context_source=source, sampler_chain="trailing2"))
    ctx = StepContext(generator=torch.Generator().manual_seed(5), shared_generator=torch.Generator().manual_seed(7))
    metrics = obj.step(model, create_diffusion("", parameterization="x0", learn_sigma=False), batch, ctx)
    assert torch.isfinite(metrics["loss"]) and metrics["frames"].item() == 6
    assert all(p.grad is not None for p in model.parameters())


class ConditionSpy(torch.nn.Module):
    """Wraps a CDiT (`.module`, DDP-style) and records the context arguments of every conditioning built."""

    def __init__(self, model):
        super().__init__()
        self.module, self.calls = model, []

    def condition(self, x_cond, y, rel_t, **kwargs):
        self.calls.append({"x_cond": x_cond, **{k: kwargs.get(k) for k in ("context_noise_level", "last_frame")}})
        return self.module.condition(x_cond, y, rel_t, **kwargs)

    def forward(self, x, t, cond):
        return self.module(x, t, cond)


def test_ar_forcing_with_context_noise_adds_x0_to_the_clean_fed_back_frame():
    """Generated frames enter the context noised to t_c ~ U{0..max}; the residual base is the frame
    before that noise, so the augmentation conditions the model but never lands in its output."""
    model = CDiT_models["CDiT-N/2"](input_size=S, context_size=K, in_channels=C, learn_sigma=False, x0_residual=True,
                                    context_noise_embed=True, generator=torch.Generator().manual_seed(0))
    spy = ConditionSpy(model.train())
    g = torch.Generator().manual_seed(3)
    batch = {"x_cond": torch.rand(2, K, C, S, S, generator=g) * 2 - 1,
             "x_target": torch.rand(2, 3, C, S, S, generator=g) * 2 - 1,
             "y": torch.rand(2, 3, 3, generator=g), "rel_t": torch.full((2, 3), 1 / 128)}
    obj = build_objective(ARForcingConfig(len_traj_pred=3, context_noise_max_t=100))
    ctx = StepContext(generator=torch.Generator().manual_seed(5), shared_generator=torch.Generator().manual_seed(7))
    metrics = obj.step(spy, create_diffusion("", parameterization="x0", learn_sigma=False), batch, ctx)
    assert torch.isfinite(metrics["loss"])
    first, later = spy.calls[0], spy.calls[1:]
    assert first["last_frame"] is None  # ground truth only: the residual base is x_cond[:, -1]
    noised = [c for c in later if (c["context_noise_level"][:, -1] > 0).all()]
    assert noised, "no step fed back a noised frame"
    for call in noised:
        assert call["last_frame"] is not None
        assert not torch.allclose(call["last_frame"], call["x_cond"][:, -1], atol=1e-3)
        # the clean frame is the mean of the noised one: x_cond = sqrt(a) * clean + sqrt(1 - a) * eps
        assert (call["last_frame"] - call["x_cond"][:, -1]).abs().mean() < 1.0


def test_rollout_with_context_noise_adds_x0_to_the_clean_generated_frame():
    from arforcing.context import ContextUpdate

    model = CDiT_models["CDiT-N/2"](input_size=S, context_size=K, in_channels=C, learn_sigma=False, x0_residual=True,
                                    context_noise_embed=True, generator=torch.Generator().manual_seed(0)).eval()
    x_cond, actions = _rollout_inputs()
    diffusion = create_diffusion("", parameterization="x0", learn_sigma=False)
    # a fresh residual model outputs exactly its residual base: with the clean base the rollout
    # stays copy-last although every generated frame re-enters the context noised to t_c = 50
    frames = rollout(model, diffusion, x_cond, actions, 1 / 128, steps="ddim2", update=ContextUpdate(noise_t=50),
                     generator=torch.Generator().manual_seed(1))
    assert torch.equal(frames, x_cond[:, -1:].expand_as(frames))


# ------------------------------------------------------------------------------------- rollout
class DDPLike(torch.nn.Module):
    """A `.module` wrapper (DDP-style) that forwards any kwargs."""

    def __init__(self, model):
        super().__init__()
        self.module = model

    def forward(self, *args, **kwargs):
        return self.module(*args, **kwargs)


def _rollout_inputs(batch=2, n=3, scale=1.0):
    g = torch.Generator().manual_seed(2)
    x_cond = (torch.rand(batch, K, C, S, S, generator=g) * 2 - 1) * scale
    return x_cond, torch.rand(batch, n, 3, generator=g) * 2 - 1


@pytest.mark.parametrize("steps", ["ddim2", 10])
@pytest.mark.parametrize("wrap", [False, True])
def test_fresh_residual_rollout_is_copy_last(steps, wrap):
    model = fresh()
    x_cond, actions = _rollout_inputs()
    diffusion = create_diffusion("", parameterization="x0", learn_sigma=False)
    net = DDPLike(model) if wrap else model
    frames = rollout(net, diffusion, x_cond, actions, 1 / 128, steps=steps, clip_denoised=True,
                     generator=[torch.Generator().manual_seed(i) for i in range(2)])
    assert frames.shape == (2, 3, C, S, S)
    assert torch.equal(frames, x_cond[:, -1:].expand_as(frames))
    one = predict_time(net, diffusion, x_cond, actions[:, 0], 4 / 128, steps=steps, clip_denoised=True)
    assert torch.equal(one, x_cond[:, -1])


def test_clip_denoised_acts_on_the_residual_prediction():
    model = fresh()
    x_cond, actions = _rollout_inputs(scale=1.5)  # partly outside [-1, 1]
    diffusion = create_diffusion("", parameterization="x0", learn_sigma=False)
    plain = rollout(model, diffusion, x_cond, actions, 1 / 128, steps="ddim2")
    clipped = rollout(model, diffusion, x_cond, actions, 1 / 128, steps="ddim2", clip_denoised=True)
    assert torch.equal(plain[:, 0], x_cond[:, -1])
    assert torch.equal(clipped[:, 0], x_cond[:, -1].clamp(-1, 1)) and not torch.equal(clipped, plain)


def test_rollout_of_a_trained_residual_model_is_its_sampling_chain():
    """One conditioning per frame (the rollout's) gives the chain run with one built at every step."""
    from arforcing.diffusion import randn_like

    model = randomised(learn_sigma=False)
    x_cond, actions = _rollout_inputs()
    diffusion = create_diffusion("", parameterization="x0", learn_sigma=False)
    frames = rollout(model, diffusion, x_cond, actions[:, :1], 1 / 128, steps=5, clip_denoised=True,
                     generator=torch.Generator().manual_seed(0))
    rel_t = torch.full((2,), 1 / 128)
    noise = randn_like(torch.empty(2, C, S, S), torch.Generator().manual_seed(0))
    chain = diffusion.respaced(5)
    each_step = chain.ddim_sample_loop(lambda x, t: predict(model, x, t, actions[:, 0], x_cond, rel_t), noise.shape,
                                       noise=noise, clip_denoised=True)
    assert not torch.equal(frames[:, 0], x_cond[:, -1])
    assert torch.equal(frames[:, 0], each_step)


# ------------------------------------------------------------------------------------- evaluation / planning
def test_checkpoint_predictor_and_planning_pass_clip_denoised(tmp_path, monkeypatch):
    import arforcing.rollout as rollout_module
    from arforcing.evaluation.world_model import CheckpointPredictor, load_world_model
    from arforcing.planning.cem import rollout_predictor

    save_model(tmp_path / "m", fresh(), ema=fresh())
    wm = load_world_model(tmp_path / "m")  # bare model dir: pixel tokenizer, x0 diffusion for a residual model
    assert wm.config.model.x0_residual and wm.config.diffusion.parameterization == "x0"
    x_cond, actions = _rollout_inputs(batch=1, n=2)
    gens = [torch.Generator().manual_seed(0)]
    predictor = CheckpointPredictor(wm, steps="ddim2", clip_denoised=True)
    assert predictor.identity()["clip_denoised"] is True
    frames = predictor.rollout(x_cond, actions, torch.tensor([1 / 128]), gens)
    assert torch.equal(frames, x_cond[:, -1:].expand_as(frames))  # copy-last end to end

    seen = []
    real = rollout_module.rollout

    def spy(*args, **kwargs):
        seen.append(kwargs.get("clip_denoised"))
        return real(*args, **kwargs)

    monkeypatch.setattr(rollout_module, "rollout", spy)
    CheckpointPredictor(wm, steps="ddim2").rollout(x_cond, actions, torch.tensor([1 / 128]), gens)
    predictor.rollout(x_cond, actions, torch.tensor([1 / 128]), gens)
    rollout_predictor(wm.model, wm.diffusion, steps="ddim2")(x_cond, actions, gens[0])
    rollout_predictor(wm.model, wm.diffusion, steps="ddim2", clip_denoised=True)(x_cond, actions, gens[0])
    assert seen == [False, True, False, True]


def test_eval_clis_have_clip_denoised_flag():
    import argparse

    from arforcing.commands.eval import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    common = ["--checkpoint", "c", "--data", "d", "--dataset", "x", "--out", "o"]
    for sub in ("visual", "plan", "closed-loop"):
        assert parser.parse_args(["eval", sub, *common]).clip_denoised is False
        assert parser.parse_args(["eval", sub, *common, "--clip-denoised"]).clip_denoised is True


def test_x0_is_clipped_only_where_the_latents_live_in_unit_range():
    from arforcing.config import apply_overrides
    from arforcing.evaluation.world_model import clip_applies
    from arforcing.tokenizers.pixel import PixelTokenizer

    class Unbounded:  # a learned latent: unit variance, no bounds
        bounded_latents = False

    assert clip_applies(PixelTokenizer(), True) and not clip_applies(PixelTokenizer(), False)
    assert not clip_applies(Unbounded(), True)
    from arforcing.tokenizers.learned_vae import LearnedVAETokenizer
    from arforcing.tokenizers.sd_vae import SDVAETokenizer

    assert not LearnedVAETokenizer.bounded_latents and not SDVAETokenizer.bounded_latents
    cfg = load_config("configs/world/recipe.yaml")
    ar = ["objective.name=ar_forcing", "objective.context_source=sampler", "objective.sampler_chain=trailing2",
          "objective.sampler_clip=true"]
    apply_overrides(cfg, ar)  # pixels: clipping is clipping the image
    with pytest.raises(ConfigError, match="sampler_clip clips x̂0 to \\[-1, 1\\], where only pixel latents live"):
        apply_overrides(load_config("configs/world/recipe.yaml"), ar + ["data.tokenizer=learned-vae"])
