"""CDiT: NWM state_dict and function (reference fixtures), registry sizes, init, conditioning, options."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from toys import predict

from arforcing.models import CDiT, CDiT_models, CDiTConfig, Conditioning, model_config, size_name

TINY_KW = dict(input_size=8, context_size=4, patch_size=2, in_channels=4, hidden_size=64, depth=2,
               num_heads=4, mlp_ratio=4.0, learn_sigma=True)
TOL = dict(atol=1e-5, rtol=1e-5)
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


@pytest.fixture(scope="module")
def tiny():
    d = FIXTURES / "nwm_cdit_tiny"
    assert json.loads((d / "config.json").read_text())["constructor_kwargs"] == TINY_KW
    model = CDiT(**TINY_KW)
    model.load_state_dict(load_file(str(d / "state_dict.safetensors")), strict=True)
    model.eval()
    return model, load_file(str(d / "inputs.safetensors")), d


def _random_model(name="CDiT-N/2", seed=0, **kw):
    """A registry model with every tensor randomised (a fresh one outputs exactly 0)."""
    g = torch.Generator().manual_seed(seed)
    model = CDiT_models[name](generator=g, **kw)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (p.shape[-1] ** -0.5 if p.ndim > 1 else 0.1))
    return model.eval()


def _inputs(model, batch=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    c, s, k = model.in_channels, model.x_embedder.input_size, model.context_size
    return dict(x=torch.randn(batch, c, s, s, generator=g), t=torch.randint(0, 1000, (batch,), generator=g),
                y=torch.rand(batch, 3, generator=g) * 2 - 1, x_cond=torch.randn(batch, k, c, s, s, generator=g),
                rel_t=torch.randint(-64, 65, (batch,), generator=g) / 128)


# ------------------------------------------------------------------ NWM reference function
def test_reference_output_and_intermediates(tiny):
    model, inp, d = tiny
    got, calls = {}, {}

    def hook(name):
        def record(module, args, output):
            n = calls.get(name, 0)
            calls[name] = n + 1
            got[name if n == 0 else f"{name}.call{n}"] = output
        return record

    ref = load_file(str(d / "intermediates.safetensors"))
    names = {k for k in ref if k != "c" and not k.endswith(".call1")}
    handles = [model.get_submodule(n).register_forward_hook(hook(n)) for n in names]
    try:
        with torch.no_grad():
            cond = model.condition(inp["x_cond"], inp["y"], inp["rel_t"])
            out = model(inp["x"], inp["t"], cond)
    finally:
        for h in handles:
            h.remove()
    # condition patch-embeds the context before forward embeds the target; NWM's forward does the target first
    got["x_embedder"], got["x_embedder.call1"] = got["x_embedder.call1"], got["x_embedder"]
    with torch.no_grad():
        got["c"] = model.t_embedder(inp["t"]) + cond.frame_embedding  # the vector forward uses
    assert set(got) == set(ref)
    for key, value in ref.items():
        # Observed max |diff| ~7e-6 (blocks.1): float32 sin/cos of t=900 amplify 1-ulp
        # differences of the frequency table between CPU math libraries.
        torch.testing.assert_close(got[key], value, **TOL, msg=lambda m: f"{key}: {m}")
    torch.testing.assert_close(out, load_file(str(d / "outputs.safetensors"))["out"], **TOL)


def test_reference_batch_independence(tiny):
    model, inp, d = tiny
    with torch.no_grad():
        full = predict(model, **inp)
        one = predict(model, **{k: v[1:] for k, v in inp.items()})
    torch.testing.assert_close(one, full[1:], atol=1e-5, rtol=1e-5)
    assert full.shape == (2, 8, 8, 8)


def test_one_conditioning_serves_every_denoising_step(tiny):
    """A Conditioning holds nothing that depends on t: built once, it gives the outputs of one built
    for each step, bit for bit (what the samplers rely on)."""
    model, inp, _ = tiny
    with torch.no_grad():
        cond = model.condition(inp["x_cond"], inp["y"], inp["rel_t"])
        assert cond.context_tokens.shape == (2, 4 * 16, 64) and cond.frame_embedding.shape == (2, 64)
        assert cond.last_frame is None and cond.batch == 2
        for t in (inp["t"], torch.tensor([500, 3]), torch.tensor([0, 999])):
            assert torch.equal(model(inp["x"], t, cond), predict(model, **{**inp, "t": t}))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cond.last_frame = inp["x"]


def test_condition_errors_name_the_argument_and_its_shape(tiny):
    model, inp, _ = tiny
    x_cond, y, rel_t = inp["x_cond"], inp["y"], inp["rel_t"]
    with pytest.raises(ValueError, match=r"x_cond \(context latents, oldest first\) must have shape "
                                         r"\(\?, 4, 4, 8, 8\), got shape \(2, 3, 4, 8, 8\)"):
        model.condition(x_cond[:, :3], y, rel_t)
    with pytest.raises(ValueError, match=r"x_cond .* got NoneType"):
        model.condition(None, y, rel_t)
    with pytest.raises(ValueError, match=r"y \(the normalised action\) must have shape \(2, 3\), got shape \(2, 2\)"):
        model.condition(x_cond, y[:, :2], rel_t)
    with pytest.raises(ValueError, match=r"rel_t \(the target frame offset / 128\) must have shape \(2,\), "
                                         r"got shape \(1,\)"):
        model.condition(x_cond, y, rel_t[:1])
    with pytest.raises(ValueError, match="context_noise_level given, but .* context_noise_embed=False"):
        model.condition(x_cond, y, rel_t, context_noise_level=torch.zeros(2, 4))
    with pytest.raises(ValueError, match="last_frame given, but this CDiT was built with x0_residual=False"):
        model.condition(x_cond, y, rel_t, last_frame=inp["x"])
    with pytest.raises(ValueError, match=r"drop_action .* must have shape \(2,\)"):
        model.condition(x_cond, y, rel_t, drop_action=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="drop_action must be a bool tensor"):
        model.condition(x_cond, y, rel_t, drop_action=torch.ones(2))


def test_forward_errors_name_what_does_not_fit_the_conditioning(tiny):
    model, inp, _ = tiny
    cond = model.condition(inp["x_cond"], inp["y"], inp["rel_t"])
    with pytest.raises(ValueError, match=r"x must have shape \(2, 4, 8, 8\) \(cond's batch\), got \(1, 4, 8, 8\)"):
        model(inp["x"][:1], inp["t"][:1], cond)
    with pytest.raises(ValueError, match=r"t must have shape \(2,\)"):
        model(inp["x"], inp["t"][:1], cond)
    with pytest.raises(ValueError, match="cond must be the Conditioning of model.condition"):
        model(inp["x"], inp["t"], inp["y"])
    other = CDiT(**{**TINY_KW, "context_size": 2})
    with pytest.raises(ValueError, match="another configuration"):
        model(inp["x"], inp["t"], other.condition(inp["x_cond"][:, :2], inp["y"], inp["rel_t"]))


def test_bf16_autocast_close_to_fp32(tiny):
    model, inp, _ = tiny
    with torch.no_grad():
        ref = predict(model, **inp)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = predict(model, **inp)
    assert torch.isfinite(out).all()
    rel = ((out.float() - ref).norm() / ref.norm()).item()
    assert rel < 0.03, rel  # NWM's own bf16 vs fp32: 0.75% relative L2


def test_unpatchify_inverts_patch_layout():
    model = CDiT_models["CDiT-N/2"](input_size=8, context_size=1, in_channels=4, learn_sigma=False)
    img = torch.arange(2 * 4 * 8 * 8, dtype=torch.float32).view(2, 4, 8, 8)
    # tokens laid out (row, col) with per-token values ordered (p_row, p_col, C)
    tokens = img.view(2, 4, 4, 2, 4, 2).permute(0, 2, 4, 3, 5, 1).reshape(2, 16, 16)
    assert torch.equal(model.unpatchify(tokens), img)


# ------------------------------------------------------------------ state dict and sizes
def test_xl_state_dict_matches_nwm_keys_and_params(fixtures_dir):
    lines = (fixtures_dir / "nwm_cdit_xl_keys.txt").read_text().splitlines()
    expected = [tuple(line.split("\t")) for line in lines if line and not line.startswith("#")]
    with torch.device("meta"):
        model = CDiT_models["CDiT-XL/2"](context_size=4, input_size=28, in_channels=4)
    got = [(k, str(tuple(v.shape))) for k, v in model.state_dict().items()]
    assert len(got) == 475
    assert got == expected
    assert sum(p.numel() for p in model.parameters()) == 1_011_959_456
    assert not list(model.buffers())


def test_nwm_sizes_param_counts(fixtures_dir):
    sizes = json.loads((fixtures_dir / "nwm_cdit_sizes.json").read_text())["models"]
    assert set(sizes) == {"CDiT-XL/2", "CDiT-L/2", "CDiT-B/2", "CDiT-S/2"}
    for name, info in sizes.items():
        with torch.device("meta"):
            model = CDiT_models[name](context_size=4, input_size=28, in_channels=4)
        assert (model.config.depth, model.hidden_size, model.num_heads) == \
            (info["depth"], info["hidden_size"], info["num_heads"]), name
        assert len(model.state_dict()) == info["n_state_dict_keys"], name
        assert sum(p.numel() for p in model.parameters()) == info["n_params"], name
        for group, n in info["params_by_group"].items():
            prefix = group.replace("blocks.*.", "")
            count = sum(p.numel() for k, p in model.named_parameters()
                        if (k.startswith(prefix) if "*" not in group
                            else k.startswith("blocks.") and f".{prefix}." in k))
            assert count == n, (name, group)


def test_registry_names_and_errors():
    assert {"CDiT-XL/2", "CDiT-L/2", "CDiT-B/2", "CDiT-S/2", "CDiT-T/2", "CDiT-N/2"} <= set(CDiT_models)
    cfg = model_config("CDiT-T/2", input_size=16, context_size=2)
    assert size_name(cfg) == "CDiT-T/2" and cfg.hidden_size == 192
    assert size_name(CDiTConfig(hidden_size=100, depth=1, num_heads=4)) is None
    with pytest.raises(TypeError, match="depth"):
        CDiT_models["CDiT-S/2"](depth=3)
    with pytest.raises(ValueError, match="unknown CDiT model"):
        model_config("CDiT-Q/2")
    with pytest.raises(ValueError, match="'hiden_size'"):
        CDiTConfig.from_dict({"hiden_size": 3})
    with pytest.raises(ValueError, match="'depth' must be int"):
        CDiTConfig.from_dict({"depth": 2.5})


def test_trainer_model_section_has_exactly_the_cdit_options():
    """The trainer's `model` section is a size name plus the CDiT arguments no size fixes, same types."""
    import dataclasses
    import typing

    from arforcing.config import ModelConfig
    from arforcing.models import CDIT_SIZES

    fixed = set().union(*CDIT_SIZES.values()) | {"mlp_ratio"}
    cdit = {f.name: f.type for f in dataclasses.fields(CDiTConfig) if f.name not in fixed}
    section = {f.name: f.type for f in dataclasses.fields(ModelConfig) if f.name != "name"}
    assert section == cdit
    assert set(ModelConfig().options()) == set(cdit)
    assert typing.get_type_hints(ModelConfig)["name"] is str


# ------------------------------------------------------------------ initialisation
def test_seeded_init_reproduces_nwm_init_exactly(fixtures_dir):
    ref = load_file(str(fixtures_dir / "nwm_cdit_tiny" / "state_dict_init.safetensors"))
    torch.manual_seed(0)
    sd = CDiT(**TINY_KW).state_dict()
    assert set(sd) == set(ref)
    for key in ref:
        assert torch.equal(sd[key], ref[key]), key


def test_init_semantics_and_generator():
    g = torch.Generator().manual_seed(3)
    state = torch.random.get_rng_state()
    model = CDiT_models["CDiT-T/2"](input_size=16, context_size=4, generator=g)
    assert torch.equal(state, torch.random.get_rng_state())  # the global RNG is untouched
    again = CDiT_models["CDiT-T/2"](input_size=16, context_size=4, generator=torch.Generator().manual_seed(3))
    sd = model.state_dict()
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in sd.items())
    zero = {k for k, v in sd.items() if not v.any()}
    expected_zero = {k for k in sd if "adaLN_modulation" in k or k.startswith("final_layer.")
                     or k.endswith("bias") and "bias_" not in k}
    assert zero == expected_zero
    d = model.hidden_size
    assert abs(sd["pos_embed"].std().item() - 0.02) < 0.002
    for key in ("t_embedder.mlp.0.weight", "time_embedder.mlp.2.weight", "y_embedder.x_emb.mlp.0.weight"):
        assert abs(sd[key].std().item() - 0.02) < 0.003, key
    for key in ("blocks.0.attn.qkv.weight", "blocks.1.mlp.fc1.weight", "blocks.2.cttn.out_proj.weight",
                "blocks.3.cttn.in_proj_weight"):
        w = sd[key]
        bound = (6 / sum(w.shape)) ** 0.5  # xavier-uniform
        assert w.abs().max() <= bound and w.abs().max() > 0.95 * bound, key
    w = sd["x_embedder.proj.weight"]
    assert w.abs().max() <= (6 / (d + w[0].numel())) ** 0.5  # xavier of the (D, C*p*p) view
    assert abs(sd["blocks.0.cttn.bias_k"].std().item() - d**-0.5) < 0.2 * d**-0.5  # xavier-normal
    inp = _inputs(model)
    assert not predict(model, **inp).any()  # adaLN-Zero: a fresh model outputs exactly 0


# ------------------------------------------------------------------ context noise embedding
def test_context_noise_embed_off_keeps_nwm_keys_and_on_is_identity_at_init():
    base = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, generator=torch.Generator().manual_seed(0))
    assert not any(k.startswith("context_noise_embedder") for k in base.state_dict())
    noisy = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, context_noise_embed=True,
                                    generator=torch.Generator().manual_seed(0))
    extra = set(noisy.state_dict()) - set(base.state_dict())
    assert extra == {f"context_noise_embedder.mlp.{i}.{p}" for i in (0, 2) for p in ("weight", "bias")}
    # trained NWM weights + a zero-initialised noise embedder = NWM's function for any noise level
    trained = _random_model(input_size=8, context_size=2)
    missing, unexpected = noisy.load_state_dict(trained.state_dict(), strict=False)
    assert set(missing) == extra and not unexpected
    noisy.eval()
    inp = _inputs(trained)
    with torch.no_grad():
        ref = predict(trained, **inp)
        levels = torch.tensor([[0.0, 500.0], [999.0, 20.0]])
        assert torch.equal(predict(noisy, **inp, context_noise_level=levels), ref)
        assert torch.equal(predict(noisy, **inp), ref)
        # once trained (non-zero output layer) the level changes the prediction, per frame
        torch.nn.init.normal_(noisy.context_noise_embedder.mlp[2].weight, generator=torch.Generator().manual_seed(1))
        a = predict(noisy, **inp, context_noise_level=torch.tensor([[0.0, 0.0], [0.0, 0.0]]))
        b = predict(noisy, **inp, context_noise_level=torch.tensor([[0.0, 300.0], [0.0, 0.0]]))
        assert torch.equal(a, predict(noisy, **inp))  # None means clean (level 0)
        assert not torch.allclose(a[0], b[0]) and torch.equal(a[1], b[1])
    with pytest.raises(ValueError, match=r"context_noise_level .* must have shape \(2, 2\)"):
        predict(noisy, **inp, context_noise_level=torch.zeros(2))


def test_gradients_flow_to_every_parameter():
    model = _random_model(input_size=8, context_size=2, context_noise_embed=True).train()
    inp = _inputs(model)
    predict(model, **inp, context_noise_level=torch.rand(2, 2) * 1000).square().mean().backward()
    no_grad = [k for k, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    assert not no_grad


def test_action_scale_multiplies_the_action_before_the_embedding_and_keeps_the_state_dict():
    trained = _random_model(input_size=8, context_size=2)
    scaled = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, action_scale=10.0).eval()
    assert scaled.state_dict().keys() == trained.state_dict().keys()  # no parameters added
    scaled.load_state_dict(trained.state_dict(), strict=True)
    inp = _inputs(trained)
    with torch.no_grad():
        assert torch.equal(predict(scaled, **inp), predict(trained, **{**inp, "y": inp["y"] * 10.0}))
        assert not torch.allclose(predict(scaled, **inp), predict(trained, **inp))
    assert model_config("CDiT-N/2").action_scale == 1.0  # NWM's function by default
    with pytest.raises(ValueError, match="action_scale"):
        CDiT_models["CDiT-N/2"](input_size=8, context_size=2, action_scale=0.0)


def test_action_guidance_contrasts_the_prediction_with_and_without_the_action():
    from arforcing.models.guidance import ActionGuidance

    model = _random_model(input_size=8, context_size=2, x0_residual=True, learn_sigma=False)
    inp = _inputs(model)
    with torch.no_grad():
        cond = predict(model, **inp)
        no_action = predict(model, **inp, drop_action=torch.ones(2, dtype=torch.bool))
        assert not torch.allclose(cond, no_action)
        # the prediction without the action is the one with a zero action embedding (what dropout trains)
        frame = model.condition(inp["x_cond"], inp["y"], inp["rel_t"], drop_action=torch.tensor([True, False]))
        assert torch.equal(frame.frame_embedding[0], model.time_embedding(inp["rel_t"])[0])
        torch.testing.assert_close(predict(ActionGuidance(model, 1.0), **inp), cond)
        torch.testing.assert_close(predict(ActionGuidance(model, 0.0), **inp), no_action)
        guided = ActionGuidance(model, 3.0)
        torch.testing.assert_close(predict(guided, **inp), no_action + 3.0 * (cond - no_action))
        assert guided.condition(inp["x_cond"], inp["y"], inp["rel_t"]).batch == 4  # with and without the action
    with pytest.raises(ValueError, match="guidance scale"):
        ActionGuidance(model, float("nan"))


def test_action_dropout_zeroes_the_action_of_some_samples_in_training_only():
    plain = _random_model(input_size=8, context_size=2)
    model = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, action_dropout=0.5)
    assert model.state_dict().keys() == plain.state_dict().keys()
    model.load_state_dict(plain.state_dict())
    y = torch.rand(64, 3)
    model.train()
    torch.manual_seed(0)
    emb = model.action_embedding(y)
    zero = (emb == 0).all(dim=1)
    assert 10 < int(zero.sum()) < 54
    torch.testing.assert_close(emb[~zero], plain.action_embedding(y)[~zero])
    model.eval()
    assert not (model.action_embedding(y) == 0).all(dim=1).any()
    with pytest.raises(ValueError, match="action_dropout"):
        CDiT_models["CDiT-N/2"](input_size=8, context_size=2, action_dropout=1.0)


def test_time_scale_multiplies_rel_t_before_the_embedding_and_keeps_the_state_dict():
    trained = _random_model(input_size=8, context_size=2)
    scaled = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, time_scale=4.0).eval()
    scaled.load_state_dict(trained.state_dict(), strict=True)
    inp = _inputs(trained)
    with torch.no_grad():
        assert torch.equal(predict(scaled, **inp), predict(trained, **{**inp, "rel_t": inp["rel_t"] * 4.0}))
    assert model_config("CDiT-N/2").time_scale == 1.0
    with pytest.raises(ValueError, match="time_scale"):
        CDiT_models["CDiT-N/2"](input_size=8, context_size=2, time_scale=-1.0)
