"""Autoregressive generation with a CDiT world model: the engine evaluation and planning share.

A rollout starts from K context latents and a sequence of N per-step actions. For every step it
samples the next frame with a chosen sampler on a respaced chain (DDIM, ancestral DDPM, or
Self Forcing's few-step `renoise`: predict x̂0, re-noise it with fresh noise to the next step),
appends it to the context and drops the oldest frame:

    ctx_0 = x_cond                                   (B, K, C, H, W), oldest first
    x_k   = sample(model | ctx_k, y = actions[:, k], rel_t = rel_t[:, k])
    ctx_{k+1} = cat(ctx_k[:, 1:], update(x_k))       update: arforcing.context.ContextUpdate
                                                     (as is, pixel round trip, context noise)

B is any batch: samples, or samples x candidates for planning (`expand_candidates`). Each frame's
conditioning (`model.condition(...)`: the context tokens and the action and rel_t embeddings) is
built once and reused by all its denoising steps: only the timestep embedding changes between
steps (the context keys/values depend on the timestep and are recomputed inside the model). A
model built with `x0_residual` (x0 = last context frame + net) adds its output to the last context
frame, or to its clean version when the rollout feeds frames back with context noise.

Randomness comes only from `generator`: a torch.Generator shared by the batch, or a list of B
generators (one per sample; then sample i's result does not depend on the rest of the batch).
Without one, a fresh generator seeded 0 is used (library code never touches the global RNG).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch

from arforcing.context import ContextUpdate, ContextWindow, condition, predicts_residual
from arforcing.diffusion import GaussianDiffusion, randn_like
from arforcing.diffusion.noise import GeneratorLike

SAMPLERS = ("ddim", "ddpm", "renoise")


# ---------------------------------------------------------------------------------- helpers
def expand_candidates(x: torch.Tensor, num_candidates: int) -> torch.Tensor:
    """Repeat every sample `num_candidates` times along the batch: (B, ...) -> (B*M, ...).

    Sample-major order: row b*M + m is candidate m of sample b (undo with `fold_candidates`).
    """
    if num_candidates < 1:
        raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
    return x.repeat_interleave(num_candidates, dim=0)


def fold_candidates(x: torch.Tensor, num_samples: int) -> torch.Tensor:
    """(B*M, ...) -> (B, M, ...), the inverse view of `expand_candidates`."""
    if x.shape[0] % num_samples:
        raise ValueError(f"batch {x.shape[0]} is not a multiple of num_samples={num_samples}")
    return x.view(num_samples, x.shape[0] // num_samples, *x.shape[1:])


def sampling_chain(diffusion: GaussianDiffusion, steps: int | str | None) -> GaussianDiffusion:
    """The respaced chain to sample on: `diffusion` itself (steps=None) or `diffusion.respaced(steps)`.

    steps: 250 / "250" = NWM's evaluation spacing (both ends included), 25, 10, "trailingN" (few
    steps starting at T - 1), or IDDPM's "leadingN" / "ddimN" (see diffusion.respace).
    Chains are cached on the diffusion object, so repeated calls build nothing.
    """
    if steps is None:
        return diffusion
    if isinstance(steps, int) and steps < 2:
        raise ValueError(f"steps must be >= 2, got {steps}")
    return diffusion.respaced(steps)


def _as_rel_t(rel_t, batch: int, steps: int, device, dtype) -> torch.Tensor:
    """scalar | (N,) | (B, N) -> (B, N) tensor."""
    r = torch.as_tensor(rel_t, dtype=dtype, device=device)
    if r.ndim == 0:
        return r.expand(batch, steps)
    if r.ndim == 1 and r.shape[0] == steps:
        return r.unsqueeze(0).expand(batch, steps)
    if r.shape == (batch, steps):
        return r
    raise ValueError(f"rel_t: expected a scalar, ({steps},) or ({batch}, {steps}); got shape {tuple(r.shape)}")


def _check_generator(generator: GeneratorLike, batch: int) -> GeneratorLike:
    if generator is None:
        return torch.Generator().manual_seed(0)
    if isinstance(generator, torch.Generator):
        return generator
    gens = list(generator)
    if len(gens) != batch or not all(isinstance(g, torch.Generator) for g in gens):
        raise ValueError(f"generator: expected a torch.Generator or a list of {batch} generators")
    return gens


def compile_for_sampling(model: torch.nn.Module, mode: str | None = None) -> torch.nn.Module:
    """`torch.compile(model)` for the samplers' many fixed-shape forwards (the `--compile` option).

    The first frame pays the compile; `model.condition` stays eager, it runs once per frame.
    `mode="reduce-overhead"` adds
    CUDA graphs on a GPU. Whether it pays is measured in benchmarks/levers.py.
    """
    return torch.compile(model, mode=mode, dynamic=False)


# ---------------------------------------------------------------------------------- sampling
@torch.no_grad()
def sample_frame(
    model: Callable,
    chain: GaussianDiffusion,
    x_cond: torch.Tensor,
    y: torch.Tensor,
    rel_t: torch.Tensor,
    *,
    sampler: str = "ddim",
    eta: float = 0.0,
    generator: GeneratorLike,
    clip_denoised: bool = False,
    context_noise_level: torch.Tensor | None = None,
    residual_frame: torch.Tensor | None = None,
) -> torch.Tensor:
    """One frame from pure noise on `chain`: x_cond (B,K,C,H,W), y (B,3), rel_t (B,) -> (B,C,H,W).

    context_noise_level: (B, K) noise level of each context frame, for models trained with context
    noise (None: the model is not told any).
    residual_frame: (B, C, H, W) the frame an x0-residual model adds its output to, when it is not
    x_cond[:, -1] (a context frame seen with context noise: its clean version; `ContextWindow`).
    """
    b, _, c, h, w = x_cond.shape
    last = residual_frame if residual_frame is not None and predicts_residual(model) else None
    kwargs = {"cond": condition(model, x_cond, y, rel_t, context_noise_level=context_noise_level, last_frame=last)}
    shape = (b, c, h, w)
    noise = randn_like(torch.empty(shape, device=x_cond.device, dtype=x_cond.dtype), generator)
    if sampler == "renoise":
        return renoise_sample_loop(chain, model, noise, model_kwargs=kwargs, generator=generator,
                                   clip_denoised=clip_denoised)
    if sampler == "ddpm":
        return chain.p_sample_loop(model, shape, noise=noise, clip_denoised=clip_denoised, model_kwargs=kwargs,
                                   generator=generator)
    return chain.ddim_sample_loop(model, shape, noise=noise, clip_denoised=clip_denoised, model_kwargs=kwargs,
                                  eta=eta, generator=generator)


def renoise_sample_loop(chain: GaussianDiffusion, model: Callable, noise: torch.Tensor, *, model_kwargs: dict,
                        generator: GeneratorLike, clip_denoised: bool = False, stop: int | None = None,
                        grad_at_stop: bool = False) -> torch.Tensor:
    """Self Forcing's few-step sampler on `chain` ("trailing4" visits 999, 749, 499, 249): at each
    step predict x̂0, then re-noise it with fresh noise to the chain's next step; returns the last x̂0.

    The chain's cumulative alphas equal the original process's at the kept timesteps, so `q_sample`
    on chain index i - 1 is the original forward process at `timestep_map[i - 1]`.
    stop: return the x̂0 of visited step `stop` (0 = the noisiest) instead of the last one: Self
        Forcing's training exit step. grad_at_stop: run that one forward with gradient enabled
        (every earlier step runs without).
    """
    last = chain.num_timesteps - 1 if stop is None else stop
    if not 0 <= last < chain.num_timesteps:
        raise ValueError(f"renoise sampler: stop = {stop} outside the chain's {chain.num_timesteps} steps")
    top = chain.num_timesteps - 1  # chain index of the noisiest step
    x = noise
    for k in range(last):
        t = torch.full((x.shape[0],), top - k, dtype=torch.long, device=x.device)
        with torch.no_grad():
            x0 = chain.p_mean_variance(model, x, t, clip_denoised=clip_denoised, model_kwargs=model_kwargs)
            x = chain.q_sample(x0["pred_xstart"], t - 1, noise=randn_like(x, generator))
    t = torch.full((x.shape[0],), top - last, dtype=torch.long, device=x.device)
    with torch.set_grad_enabled(grad_at_stop):
        out = chain.p_mean_variance(model, x, t, clip_denoised=clip_denoised, model_kwargs=model_kwargs)
    return out["pred_xstart"]


def _check_common(sampler: str, eta: float, x_cond: torch.Tensor) -> None:
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler {sampler!r}: expected one of {SAMPLERS}")
    if eta < 0:
        raise ValueError(f"eta must be >= 0, got {eta}")
    if x_cond.ndim != 5:
        raise ValueError(f"x_cond: expected (B, K, C, H, W), got shape {tuple(x_cond.shape)}")


def rollout(
    model: Callable,
    diffusion: GaussianDiffusion,
    x_cond: torch.Tensor,
    actions: torch.Tensor,
    rel_t: float | torch.Tensor,
    *,
    sampler: str = "ddim",
    steps: int | str | None = None,
    eta: float = 0.0,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
    update: ContextUpdate = ContextUpdate(),
    tokenizer: Any = None,
    return_all: bool = True,
    clip_denoised: bool = False,
    on_frame: Callable[[int], None] | None = None,
) -> torch.Tensor:
    """Generate N frames autoregressively.

    x_cond: (B, K, C, H, W) context latents, oldest first; actions: (B, N, 3) per-step actions;
    rel_t: scalar, (N,) or (B, N) relative time of each step's target (1/128 per frame at the
    dataset's frame rate). sampler "ddim" (eta >= 0; 0 = deterministic), "ddpm" (ancestral,
    eta ignored) or "renoise" (Self Forcing's few-step sampler, eta ignored; steps="trailing4");
    steps: respaced chain length (10, 25, 250, "ddimN"; None = `diffusion` as is).
    update: how a generated frame enters the context (`arforcing.context.ContextUpdate`, the same
    code AR Forcing trains with): as is, through a pixel round trip (needs `tokenizer`), and/or
    noised to `update.noise_t` on `diffusion`'s table and labelled so (a context-noise model; the
    ground-truth context is labelled 0). The returned frames are the sampled latents in every mode.
    on_frame: called with B after each generated step (a progress bar's update).
    Returns (B, N, C, H, W), or only the last frame (B, C, H, W) with return_all=False.
    """
    _check_common(sampler, eta, x_cond)
    update.check(tokenizer=tokenizer, diffusion=diffusion)
    b = x_cond.shape[0]
    if actions.ndim != 3 or actions.shape[0] != b or actions.shape[2] != 3:
        raise ValueError(f"actions: expected ({b}, N, 3), got shape {tuple(actions.shape)}")
    n = actions.shape[1]
    if n < 1:
        raise ValueError("actions: a rollout needs at least one step")
    rel = _as_rel_t(rel_t, b, n, x_cond.device, x_cond.dtype)
    actions = actions.to(device=x_cond.device, dtype=x_cond.dtype)
    gen = _check_generator(generator, b)
    chain = sampling_chain(diffusion, steps)

    window = ContextWindow.ground_truth(x_cond, noise_levels=update.noise_t > 0)
    frames: list[torch.Tensor] = []
    frame = x_cond[:, -1]
    for k in range(n):
        frame = sample_frame(model, chain, window.frames, actions[:, k], rel[:, k], sampler=sampler, eta=eta,
                             generator=gen, clip_denoised=clip_denoised, context_noise_level=window.levels,
                             residual_frame=window.residual_frame)
        if return_all:
            frames.append(frame)
        if on_frame is not None:
            on_frame(b)
        if k + 1 < n:  # the context after the last step is never used
            new, level, clean = update.apply(frame, tokenizer=tokenizer, diffusion=diffusion, generator=gen)
            window = window.push(new, level, clean)
    return torch.stack(frames, dim=1) if return_all else frame


def predict_time(
    model: Callable,
    diffusion: GaussianDiffusion,
    x_cond: torch.Tensor,
    y: torch.Tensor,
    rel_t: float | torch.Tensor,
    *,
    sampler: str = "ddim",
    steps: int | str | None = None,
    eta: float = 0.0,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
    clip_denoised: bool = False,
) -> torch.Tensor:
    """NWM's "time" mode: one direct prediction k frames ahead.

    x_cond (B, K, C, H, W); y (B, 3) the action to the target (normalised cumulative pose);
    rel_t scalar or (B,) = k/128. Same samplers and generator semantics as `rollout`.
    Returns (B, C, H, W).
    """
    _check_common(sampler, eta, x_cond)
    b = x_cond.shape[0]
    if y.shape != (b, 3):
        raise ValueError(f"y: expected ({b}, 3), got shape {tuple(y.shape)}")
    rel = torch.as_tensor(rel_t, dtype=x_cond.dtype, device=x_cond.device)
    if rel.ndim == 0:
        rel = rel.expand(b)
    elif rel.shape != (b,):
        raise ValueError(f"rel_t: expected a scalar or ({b},), got shape {tuple(rel.shape)}")
    gen = _check_generator(generator, b)
    return sample_frame(model, sampling_chain(diffusion, steps), x_cond, y.to(x_cond), rel, sampler=sampler,
                        eta=eta, generator=gen, clip_denoised=clip_denoised)
