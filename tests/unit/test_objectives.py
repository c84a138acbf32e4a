"""Objectives: parallel (NWM) and AR Forcing, with every context-update source.

Uses the real CDiT (nano size, 8x8 latents) and the real diffusion; model weights are perturbed
away from the adaLN-Zero init so gradients reach every parameter.
"""

from __future__ import annotations

import pytest
import torch

from arforcing.config import ObjectiveConfig
from arforcing.training.objectives.ar_forcing import ARForcingConfig
from arforcing.training.objectives.parallel import ParallelConfig
from arforcing.diffusion import create_diffusion
from arforcing.models import CDiT_models
from arforcing.tokenizers.pixel import PixelTokenizer
from arforcing.training.objectives import OBJECTIVES, StepContext, build_objective

B, K, C, S, L, G = 2, 4, 3, 8, 3, 2


def make_model(seed=0, context_noise_embed=False):
    g = torch.Generator().manual_seed(seed)
    model = CDiT_models["CDiT-N/2"](input_size=S, context_size=K, in_channels=C, generator=g,
                                    context_noise_embed=context_noise_embed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model


def ar_batch(seed=1, n=L):
    g = torch.Generator().manual_seed(seed)
    return {
        "x_cond": torch.randn(B, K, C, S, S, generator=g),
        "x_target": torch.randn(B, n, C, S, S, generator=g),
        "y": torch.rand(B, n, 3, generator=g) * 2 - 1,
        "rel_t": torch.full((B, n), 1 / 128),
    }


def parallel_batch(seed=2):
    g = torch.Generator().manual_seed(seed)
    return {
        "x_cond": torch.randn(B, K, C, S, S, generator=g),
        "x_target": torch.randn(B, G, C, S, S, generator=g),
        "y": torch.rand(B, G, 3, generator=g) * 2 - 1,
        "rel_t": torch.randint(-64, 65, (B, G), generator=g).float() / 128,
    }


def ctx(seed=5, shared_seed=7, tokenizer=None):
    return StepContext(generator=torch.Generator().manual_seed(seed),
                       shared_generator=torch.Generator().manual_seed(shared_seed), tokenizer=tokenizer)


def grads(model):
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


class Recorder(torch.nn.Module):
    """Wraps a model and records every forward's x, t, grad mode and the inputs its conditioning was
    built from (and keeps the grad graph intact)."""

    def __init__(self, model):
        super().__init__()
        self.model = model
        self.calls = []

    def condition(self, x_cond, y, rel_t, **kwargs):
        inputs = {"x_cond": x_cond, "y": y, "rel_t": rel_t, **{k: v for k, v in kwargs.items() if v is not None}}
        return self.model.condition(x_cond, y, rel_t, **kwargs), {k: v.detach().clone() for k, v in inputs.items()}

    def forward(self, x, t, cond):
        cond, inputs = cond
        self.calls.append({"x": x.detach().clone(), "t": t.clone(), "grad": torch.is_grad_enabled(), **inputs})
        return self.model(x, t, cond)


def test_registry_and_unknown_objective():
    assert {"parallel", "ar_forcing"} <= set(OBJECTIVES)
    with pytest.raises(ValueError, match="ar_forcing"):
        build_objective(ObjectiveConfig(name="nope"))


def test_ar_accumulated_gradient_equals_one_graph_mean_loss():
    diffusion = create_diffusion("")
    model = make_model()
    batch = ar_batch()
    obj = build_objective(ARForcingConfig(len_traj_pred=L))
    metrics = obj.step(model, diffusion, batch, ctx())
    got = grads(model)
    assert metrics["frames"].item() == B * L and len([k for k in metrics if k.startswith("loss_step_")]) == L

    # Reference: the same draws, all L losses in one graph with detached x̂0 contexts, one backward.
    model.zero_grad(set_to_none=True)
    g = torch.Generator().manual_seed(5)
    context, losses = batch["x_cond"], []
    for i in range(L):
        t = torch.randint(0, diffusion.num_timesteps, (B,), generator=g)
        noise = torch.randn(batch["x_target"][:, i].shape, generator=g)
        cond = model.condition(context, batch["y"][:, i], batch["rel_t"][:, i])
        out = diffusion.training_losses(model, batch["x_target"][:, i], t, noise=noise, model_kwargs={"cond": cond})
        losses.append(out["loss"].mean())
        context = torch.cat([context[:, 1:], out["pred_xstart"].detach()[:, None]], dim=1)
    mean_loss = torch.stack(losses).mean()
    mean_loss.backward()
    want = grads(model)
    assert set(got) == set(want) and len(got) == len(list(model.parameters()))
    worst = max((got[n] - want[n]).abs().max().item() for n in want)
    assert worst <= 1e-6, worst
    assert abs(metrics["loss"].item() - mean_loss.item()) <= 1e-6
    for i in range(L):
        assert metrics[f"loss_step_{i + 1:02d}"].item() == pytest.approx(losses[i].item(), abs=1e-6)


def test_ar_no_gradient_reaches_previous_prediction():
    diffusion = create_diffusion("")
    model = Recorder(make_model())
    captured = []

    class Capture:
        """The real diffusion, but every pred_xstart gets a hook counting gradients that reach it."""

        num_timesteps = diffusion.num_timesteps

        def training_losses(self, *args, **kwargs):
            out = diffusion.training_losses(*args, **kwargs)
            hits = []
            out["pred_xstart"].register_hook(lambda grad: hits.append(grad.abs().sum().item()))
            captured.append((out["pred_xstart"], hits))
            return out

    obj = build_objective(ARForcingConfig(len_traj_pred=L))
    obj.step(model, Capture(), ar_batch(), ctx())
    assert len(captured) == L
    assert all(hits == [] for _, hits in captured), "a later step's loss reached an earlier x̂0"
    # the contexts handed to step i+1 are the (detached) x̂0 of step i, and the window slides
    for i in range(1, L):
        prev, cur = model.calls[i - 1], model.calls[i]
        assert torch.equal(cur["x_cond"][:, -1], captured[i - 1][0].detach())
        assert torch.equal(cur["x_cond"][:, :-1], prev["x_cond"][:, 1:])
    # control: the hook does fire when a gradient does reach x̂0
    batch = ar_batch()
    kwargs = {"cond": model.condition(batch["x_cond"], batch["y"][:, 0], batch["rel_t"][:, 0])}
    Capture().training_losses(model, batch["x_target"][:, 0], torch.tensor([5, 500]), model_kwargs=kwargs)
    captured[-1][0].sum().backward()
    assert captured[-1][1] and captured[-1][1][0] > 0


def test_ar_capped_t_context_is_extra_nograd_forward_at_capped_t():
    diffusion = create_diffusion("")
    base = make_model()
    batch = ar_batch(n=2)
    cap = 150
    model = Recorder(base)
    cfg = ARForcingConfig(len_traj_pred=2, context_source="x0_capped_t", t_cap=cap)
    build_objective(cfg).step(model, diffusion, batch, ctx())
    # calls: train step 1, capped no-grad forward, train step 2
    assert [c["grad"] for c in model.calls] == [True, False, True]
    g = torch.Generator().manual_seed(5)
    t = torch.randint(0, 1000, (B,), generator=g)
    noise = torch.randn(B, C, S, S, generator=g)
    t_c = t.clamp(max=cap)
    assert torch.equal(model.calls[1]["t"], t_c)
    x_tc = diffusion.q_sample(batch["x_target"][:, 0], t_c, noise=noise)
    with torch.no_grad():
        cond = base.condition(batch["x_cond"], batch["y"][:, 0], batch["rel_t"][:, 0])
        want = diffusion.p_mean_variance(base, x_tc, t_c, model_kwargs={"cond": cond})["pred_xstart"]
    got = model.calls[2]["x_cond"][:, -1]
    assert torch.allclose(got, want, atol=1e-6)
    # a cap above every t gives back the training forward's own x̂0
    model2 = Recorder(base)
    build_objective(ARForcingConfig(len_traj_pred=2, context_source="x0_capped_t",
                                    t_cap=10_000)).step(model2, diffusion, batch, ctx())
    model3 = Recorder(base)
    build_objective(ARForcingConfig(len_traj_pred=2)).step(model3, diffusion, batch, ctx())
    assert torch.allclose(model2.calls[2]["x_cond"][:, -1], model3.calls[1]["x_cond"][:, -1], atol=1e-6)
    if (t > cap).any():
        assert not torch.allclose(got, model3.calls[1]["x_cond"][:, -1], atol=1e-3)


def test_ar_sampler_context_is_a_k_step_ddim_sample():
    diffusion = create_diffusion("")
    base = make_model()
    batch = ar_batch(n=2)
    model = Recorder(base)
    cfg = ARForcingConfig(len_traj_pred=2, context_source="sampler", sampler_chain="trailing3")
    build_objective(cfg).step(model, diffusion, batch, ctx())
    assert [c["grad"] for c in model.calls] == [True, False, False, False, True]
    g = torch.Generator().manual_seed(5)
    torch.randint(0, 1000, (B,), generator=g)
    torch.randn(B, C, S, S, generator=g)
    z = torch.randn(B, C, S, S, generator=g)
    cond = base.condition(batch["x_cond"], batch["y"][:, 0], batch["rel_t"][:, 0])
    want = diffusion.respaced("trailing3").ddim_sample_loop(base, (B, C, S, S), noise=z, model_kwargs={"cond": cond})
    assert torch.allclose(model.calls[4]["x_cond"][:, -1], want, atol=1e-6)


def test_ar_ground_truth_context_is_teacher_forcing_on_the_window():
    """The control source: step i sees the window's true frames, and no extra forward runs."""
    diffusion = create_diffusion("")
    batch = ar_batch(n=3)
    model = Recorder(make_model())
    cfg = ARForcingConfig(len_traj_pred=3, context_source="ground_truth")
    build_objective(cfg).step(model, diffusion, batch, ctx())
    assert [c["grad"] for c in model.calls] == [True, True, True]
    frames = torch.cat([batch["x_cond"], batch["x_target"]], dim=1)
    for i, call in enumerate(model.calls):
        assert torch.equal(call["x_cond"], frames[:, i : i + K])


def test_ar_pixel_roundtrip_clips_through_the_tokenizer():
    diffusion = create_diffusion("")
    base = make_model()
    batch = ar_batch(n=2)
    plain, rt = Recorder(base), Recorder(base)
    build_objective(ARForcingConfig(len_traj_pred=2)).step(plain, diffusion, batch, ctx())
    tok = PixelTokenizer()
    build_objective(ARForcingConfig(len_traj_pred=2, pixel_roundtrip=True)).step(
        rt, diffusion, batch, ctx(tokenizer=tok))
    x0_hat = plain.calls[1]["x_cond"][:, -1]
    assert x0_hat.abs().max() > 1  # so the clip matters
    assert torch.equal(rt.calls[1]["x_cond"][:, -1], x0_hat.clamp(-1, 1))
    with pytest.raises(ValueError, match="tokenizer"):
        build_objective(ARForcingConfig(len_traj_pred=2, pixel_roundtrip=True)).step(
            Recorder(base), diffusion, batch, ctx())


def test_ar_context_noise_levels_reach_the_model():
    diffusion = create_diffusion("")
    model = Recorder(make_model(context_noise_embed=True))
    cfg = ARForcingConfig(len_traj_pred=L, context_noise_max_t=100)
    build_objective(cfg).step(model, diffusion, ar_batch(), ctx())
    levels = [c["context_noise_level"] for c in model.calls]
    assert torch.equal(levels[0], torch.zeros(B, K, dtype=torch.long))  # ground-truth frames are clean
    for i in range(1, L):
        assert torch.equal(levels[i][:, :-1], levels[i - 1][:, 1:])  # levels slide with their frames
        assert (levels[i][:, -1] >= 0).all() and (levels[i][:, -1] <= 100).all()
    assert levels[-1][:, -(L - 1):].any()


def test_ar_sampled_length_is_shared_across_ranks():
    diffusion = create_diffusion("")
    cfg = ARForcingConfig(len_traj_pred=L, len_traj_pred_choices=[1, 2, 3])
    lengths = []
    for rank_seed in (11, 12):  # two "ranks": different own streams, same shared stream
        c = ctx(seed=rank_seed, shared_seed=3)
        obj = build_objective(cfg)
        lengths.append([int(obj.step(make_model(), diffusion, ar_batch(), c)["len_traj_pred"]) for _ in range(4)])
    assert lengths[0] == lengths[1]
    assert len(set(lengths[0])) > 1


def test_ar_peak_saved_activations_do_not_grow_with_length():
    diffusion = create_diffusion("")

    def peak_saved_bytes(n):
        live, peak = [0], [0]

        class Held:
            def __init__(self, t):
                self.t, self.n = t, t.numel() * t.element_size()
                live[0] += self.n
                peak[0] = max(peak[0], live[0])

            def __del__(self):
                live[0] -= self.n

        model = make_model()
        obj = build_objective(ARForcingConfig(len_traj_pred=n))
        with torch.autograd.graph.saved_tensors_hooks(Held, lambda h: h.t):
            obj.step(model, diffusion, ar_batch(n=n), ctx())
        return peak[0]

    short, long = peak_saved_bytes(2), peak_saved_bytes(6)
    assert short > 0
    assert long <= 1.01 * short, (short, long)


def test_parallel_loss_and_gradient_match_independent_targets():
    diffusion = create_diffusion("")
    model = Recorder(make_model())
    batch = parallel_batch()
    metrics = build_objective(ParallelConfig()).step(model, diffusion, batch, ctx())
    got = grads(model)
    assert metrics["frames"].item() == B * G and metrics["samples"].item() == B
    call = model.calls[0]
    # target b*G + j is conditioned on item b's context
    for b in range(B):
        for j in range(G):
            assert torch.equal(call["x_cond"][b * G + j], batch["x_cond"][b])
            assert torch.equal(call["y"][b * G + j], batch["y"][b, j])
    model.zero_grad(set_to_none=True)
    g = torch.Generator().manual_seed(5)
    t = torch.randint(0, 1000, (B * G,), generator=g)
    noise = torch.randn(B * G, C, S, S, generator=g)
    losses = []
    for n in range(B * G):  # each target alone: an independent diffusion sample with its own t
        b, j = divmod(n, G)
        cond = model.model.condition(batch["x_cond"][b][None], batch["y"][b, j][None], batch["rel_t"][b, j][None])
        out = diffusion.training_losses(model.model, batch["x_target"][b, j][None], t[n:n + 1],
                                        noise=noise[n:n + 1], model_kwargs={"cond": cond})
        losses.append(out["loss"])
    ref = torch.cat(losses).mean()
    ref.backward()
    assert metrics["loss"].item() == pytest.approx(ref.item(), abs=1e-5)
    worst = max((got[n] - p.grad).abs().max().item() for n, p in model.named_parameters() if p.grad is not None)
    assert worst <= 1e-5, worst
