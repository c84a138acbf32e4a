"""arforcing.rollout: context shift semantics, samplers, determinism, batching, both context updates, time mode."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
import torch.nn as nn

from arforcing.context import ContextUpdate
from arforcing.diffusion import create_diffusion
from arforcing.rollout import expand_candidates, fold_candidates, predict_time, rollout, sampling_chain

K, C, S = 2, 4, 8  # context frames, latent channels, latent size


class OldestPlusAction(nn.Module):
    """x0-predicting stand-in with the CDiT calling convention: x̂0 = oldest context frame + y_x + rel_t.

    Under DDIM (eta 0) with x0 prediction the final sample is exactly x̂0, so a rollout must give
    a sequence that can be written down by hand. `condition` returns its inputs and records the
    context and levels it was given.
    """

    def __init__(self):
        super().__init__()
        self.forward_calls = 0
        self.t_seen: list[torch.Tensor] = []
        self.contexts: list[torch.Tensor] = []
        self.levels: list[torch.Tensor | None] = []

    def condition(self, x_cond, y, rel_t, *, context_noise_level=None, last_frame=None):
        self.contexts.append(x_cond.clone())
        self.levels.append(None if context_noise_level is None else context_noise_level.clone())
        return SimpleNamespace(oldest=x_cond[:, 0], y=y, rel_t=rel_t)

    def forward(self, x, t, cond):
        self.forward_calls += 1
        self.t_seen.append(t.clone())
        x0 = cond.oldest + (cond.y[:, 0] + cond.rel_t).view(-1, 1, 1, 1)
        return torch.cat([x0, torch.zeros_like(x0)], dim=1)  # learn_sigma: variance values 0


class PerStepCondition(nn.Module):
    """Wraps a CDiT and rebuilds its conditioning at every denoising step instead of once per frame."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def condition(self, *args, **kwargs):
        return args, kwargs

    def forward(self, x, t, cond):
        args, kwargs = cond
        return self.model(x, t, self.model.condition(*args, **kwargs))


class ScaleTokenizer:
    """A pixel-like stand-in: latent = image / 2, so decode -> clamp [-1, 1] -> encode clamps latents to +-0.5."""

    def encode(self, images, generator=None):
        return images * 0.5

    def decode(self, latents):
        return latents * 2.0


def expected_oldest_plus(x_cond, actions, rel_t, update=lambda x: x):
    ctx, out = x_cond, []
    for k in range(actions.shape[1]):
        frame = ctx[:, 0] + (actions[:, k, 0] + rel_t[:, k]).view(-1, 1, 1, 1)
        out.append(frame)
        ctx = torch.cat([ctx[:, 1:], update(frame).unsqueeze(1)], dim=1)
    return torch.stack(out, dim=1)


@pytest.fixture(scope="module")
def x0_diffusion():
    return create_diffusion("", predict_xstart=True)


@pytest.fixture(scope="module")
def eps_diffusion():
    return create_diffusion("")


@pytest.fixture(scope="module")
def cdit():
    from arforcing.models import CDiT_models

    model = CDiT_models["CDiT-N/2"](input_size=S, context_size=K, in_channels=C, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # NWM's init zeroes adaLN and the final layer (output 0): perturb everything
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    return model.eval()


def inputs(b=2, n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x_cond = torch.randn(b, K, C, S, S, generator=g) * 0.3
    actions = torch.rand(b, n, 3, generator=g) * 2 - 1
    return x_cond, actions


def test_context_shift_semantics(x0_diffusion):
    model = OldestPlusAction()
    x_cond, actions = inputs(b=2, n=4)
    rel = torch.tensor([1.0, 2.0, 3.0, 4.0]) / 128
    got = rollout(model, x0_diffusion, x_cond, actions, rel, sampler="ddim", steps=10)
    want = expected_oldest_plus(x_cond, actions, rel.expand(2, 4))
    assert got.shape == (2, 4, C, S, S)
    assert torch.allclose(got, want, atol=1e-6), (got - want).abs().max()
    # 4 frames x 10 denoising steps, the conditioning built once per frame
    assert model.forward_calls == 40 and len(model.contexts) == 4
    # The model sees the ORIGINAL timesteps of the 10-step chain, highest first.
    assert model.t_seen[0].tolist() == [999, 999] and model.t_seen[9].tolist() == [0, 0]
    assert sorted({int(t[0]) for t in model.t_seen[:10]}) == sampling_chain(x0_diffusion, 10).timestep_map.tolist()


def test_pixel_roundtrip_context_update(x0_diffusion):
    model = OldestPlusAction()
    x_cond, actions = inputs(b=2, n=4, seed=3)
    actions = actions * 1.5  # push frames beyond +-0.5 so the clamp in the round trip matters
    rel = torch.full((2, 4), 1 / 128)
    tok = ScaleTokenizer()
    got = rollout(model, x0_diffusion, x_cond, actions, rel, steps=5, update=ContextUpdate(pixel_roundtrip=True),
                  tokenizer=tok)
    want = expected_oldest_plus(x_cond, actions, rel, update=lambda x: x.clamp(-0.5, 0.5))
    assert torch.allclose(got, want, atol=1e-6)
    latent = rollout(model, x0_diffusion, x_cond, actions, rel, steps=5)
    assert not torch.allclose(got, latent, atol=1e-3)  # the modes really differ here
    with pytest.raises(ValueError, match="tokenizer"):
        rollout(model, x0_diffusion, x_cond, actions, rel, steps=5, update=ContextUpdate(pixel_roundtrip=True))
    with pytest.raises(ValueError, match="context noise level -1"):
        rollout(model, x0_diffusion, x_cond, actions, rel, steps=5, update=ContextUpdate(noise_t=-1))


@pytest.mark.parametrize("sampler,steps", [("ddim", 10), ("ddpm", 10), ("ddim", "ddim25")])
def test_cdit_shapes_and_determinism(cdit, eps_diffusion, sampler, steps):
    x_cond, actions = inputs(b=2, n=2)
    kw = dict(sampler=sampler, steps=steps, eta=0.5 if sampler == "ddim" else 0.0)
    a = rollout(cdit, eps_diffusion, x_cond, actions, 1 / 128, generator=torch.Generator().manual_seed(9), **kw)
    b = rollout(cdit, eps_diffusion, x_cond, actions, 1 / 128, generator=torch.Generator().manual_seed(9), **kw)
    c = rollout(cdit, eps_diffusion, x_cond, actions, 1 / 128, generator=torch.Generator().manual_seed(10), **kw)
    assert a.shape == (2, 2, C, S, S) and torch.isfinite(a).all()
    assert torch.equal(a, b) and not torch.allclose(a, c)
    last = rollout(cdit, eps_diffusion, x_cond, actions, 1 / 128, generator=torch.Generator().manual_seed(9),
                   return_all=False, **kw)
    assert torch.equal(last, a[:, -1])


def test_no_global_rng(cdit, eps_diffusion):
    x_cond, actions = inputs(b=1, n=1)
    torch.manual_seed(0)
    state = torch.get_rng_state()
    a = rollout(cdit, eps_diffusion, x_cond, actions, 1 / 128, sampler="ddpm", steps=5)
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(a, rollout(cdit, eps_diffusion, x_cond, actions, 1 / 128, sampler="ddpm", steps=5))


def test_batch_invariance_with_per_sample_generators(cdit, x0_diffusion):
    # x0 prediction keeps this random-weight CDiT's frames O(1) (eps prediction would blow them
    # up), so atol 1e-5 is a real check.
    x_cond, actions = inputs(b=3, n=2, seed=5)
    rel = torch.tensor([[1.0, 1.0], [2.0, 2.0], [4.0, 4.0]]) / 128
    gens = lambda seeds: [torch.Generator().manual_seed(s) for s in seeds]  # noqa: E731
    batch = rollout(cdit, x0_diffusion, x_cond, actions, rel, sampler="ddpm", steps=8, generator=gens([1, 2, 3]))
    alone = rollout(cdit, x0_diffusion, x_cond[1:2], actions[1:2], rel[1:2], sampler="ddpm", steps=8,
                    generator=gens([2]))
    assert torch.allclose(alone, batch[1:2], atol=1e-5), (alone - batch[1:2]).abs().max()


def test_one_conditioning_per_frame_gives_the_rollout_of_one_per_step(cdit, x0_diffusion):
    x_cond, actions = inputs(b=2, n=2, seed=7)
    a = rollout(cdit, x0_diffusion, x_cond, actions, 1 / 128, steps=6, generator=torch.Generator().manual_seed(0))
    b = rollout(PerStepCondition(cdit), x0_diffusion, x_cond, actions, 1 / 128, steps=6,
                generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)


def test_candidates(cdit, x0_diffusion):
    x_cond, _ = inputs(b=2, n=1)
    m = 3
    ctx = expand_candidates(x_cond, m)
    assert ctx.shape == (6, K, C, S, S) and torch.equal(ctx[4], x_cond[1])
    cand = torch.rand(2, m, 2, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1
    cand[:, 1] = cand[:, 0]  # candidates 0 and 1 share their actions
    gens = [torch.Generator().manual_seed(50 + i % m) for i in range(2 * m)]  # same noise per candidate slot
    out = rollout(cdit, x0_diffusion, ctx, cand.flatten(0, 1), 1 / 128, steps=5, generator=gens)
    out = fold_candidates(out, 2)
    assert out.shape == (2, m, 2, C, S, S)
    gens2 = [torch.Generator().manual_seed(50) for _ in range(2)]
    same = rollout(cdit, x0_diffusion, x_cond, cand[:, 0], 1 / 128, steps=5, generator=gens2)
    assert torch.allclose(out[:, 0], same, atol=1e-5)
    assert not torch.allclose(out[:, 0], out[:, 2], atol=1e-3)
    with pytest.raises(ValueError):
        fold_candidates(out.flatten(0, 1)[:5], 2)


def test_predict_time(x0_diffusion, cdit, eps_diffusion):
    model = OldestPlusAction()
    x_cond, actions = inputs(b=2, n=1)
    rel = torch.tensor([4.0, 16.0]) / 128
    got = predict_time(model, x0_diffusion, x_cond, actions[:, 0], rel, steps=10)
    assert torch.allclose(got, x_cond[:, 0] + (actions[:, 0, 0] + rel).view(-1, 1, 1, 1), atol=1e-6)
    # Time mode is a one-step rollout through the same sampling code.
    a = predict_time(cdit, eps_diffusion, x_cond, actions[:, 0], rel, sampler="ddpm", steps=5,
                     generator=torch.Generator().manual_seed(4))
    b = rollout(cdit, eps_diffusion, x_cond, actions, rel[:, None], sampler="ddpm", steps=5,
                generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b[:, 0])


def test_bad_inputs(x0_diffusion):
    model = OldestPlusAction()
    x_cond, actions = inputs(b=2, n=2)
    with pytest.raises(ValueError, match="sampler"):
        rollout(model, x0_diffusion, x_cond, actions, 0.0, sampler="euler")
    with pytest.raises(ValueError, match="actions"):
        rollout(model, x0_diffusion, x_cond, actions[:, :, :2], 0.0)
    with pytest.raises(ValueError, match="rel_t"):
        rollout(model, x0_diffusion, x_cond, actions, torch.zeros(3))
    with pytest.raises(ValueError, match="generator"):
        rollout(model, x0_diffusion, x_cond, actions, 0.0, generator=[torch.Generator()])
    with pytest.raises(ValueError, match="x_cond"):
        predict_time(model, x0_diffusion, x_cond[:, 0], actions[:, 0], 0.0)


def test_context_noise_rollout_labels_generated_frames_with_their_trained_level(x0_diffusion):
    """Ground-truth frames are labelled 0; every generated frame enters noised to noise_t and labelled so,
    exactly as AR Forcing's training pushes it (arforcing.context.ContextUpdate)."""
    from arforcing.context import ContextWindow

    model = OldestPlusAction()
    x_cond, actions = inputs(b=2, n=3, seed=4)
    rel = torch.full((2, 3), 1 / 128)
    gen = torch.Generator().manual_seed(9)
    rollout(model, x0_diffusion, x_cond, actions, rel, steps=2, update=ContextUpdate(noise_t=50), generator=gen)
    assert [lv.tolist() for lv in model.levels] == [[[0, 0]] * 2, [[0, 50]] * 2, [[50, 50]] * 2]  # per frame
    # the pushed frame is q(x_hat, 50): reproduce the window update with the same generator draws
    first = model.contexts[0]
    gen2 = torch.Generator().manual_seed(9)
    chain = sampling_chain(x0_diffusion, 2)
    noise = torch.randn((2, C, S, S), generator=gen2)
    fresh = OldestPlusAction()
    frame = chain.ddim_sample_loop(fresh, (2, C, S, S), noise=noise,
                                   model_kwargs={"cond": fresh.condition(first, actions[:, 0], rel[:, 0])})
    window = ContextWindow.ground_truth(first, noise_levels=True)
    new, level, clean = ContextUpdate(noise_t=50).apply(frame, diffusion=x0_diffusion, generator=gen2)
    window = window.push(new, level, clean)
    assert torch.allclose(model.contexts[1], window.frames, atol=1e-6)
    assert not torch.allclose(window.frames[:, -1], frame, atol=1e-3)  # it really was noised
    assert torch.equal(window.residual_frame, frame)  # what an x0-residual model adds its output to
    with pytest.raises(ValueError, match="context noise level -1"):
        ContextUpdate(noise_t=-1).check()
