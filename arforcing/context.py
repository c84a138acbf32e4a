"""The context window a world model conditions on: one implementation for training and inference.

A window holds the last K frames, oldest first, and each frame's noise level (0 = clean, what
ground-truth frames always have). A generated frame enters the window through `ContextUpdate`,
which applies the same two optional transformations in AR Forcing training and in rollouts:

  1. `pixel_roundtrip`: decode -> clip to [-1, 1] -> encode, what NWM's evaluation does between
     rollout steps (the tokenizer's posterior sample comes from the caller's generator);
  2. `noise_t`: noise the frame to level t_c on the training diffusion's table and label it t_c,
     for models built with `context_noise_embed`. Training draws t_c ~ U{0..max} per frame
     (`noise_levels`); a rollout uses one fixed level, which must lie in that trained range.
     The noise is an augmentation of what the model *conditions on*: a model that predicts x0 as
     a residual on the last context frame (`x0_residual`) adds its output to that frame as it
     was before the noise (`ContextWindow.residual_frame`), so the augmentation never lands in
     the prediction itself.

The paper's point is that training should see what inference sees; keeping both paths in this
module is how the code says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch

from arforcing.diffusion.noise import GeneratorLike, randn_like


@dataclass(frozen=True)
class ContextUpdate:
    """How a generated frame is transformed before it enters the context.

    pixel_roundtrip: decode -> clip -> encode through `tokenizer`.
    noise_t: fixed context-noise level of generated frames (0 = clean); needs a model with
        `context_noise_embed`. Training may instead pass per-frame levels to `apply`.
    """

    pixel_roundtrip: bool = False
    noise_t: int = 0

    def check(self, tokenizer: Any = None, diffusion: Any = None) -> None:
        if self.pixel_roundtrip and tokenizer is None:
            raise ValueError("pixel_roundtrip needs a tokenizer (the one the latents came from)")
        if self.noise_t < 0:
            raise ValueError(f"context noise level {self.noise_t}: expected >= 0")
        if self.noise_t > 0 and diffusion is None:
            raise ValueError("a context noise level > 0 needs the training diffusion (its noise table)")

    def apply(self, frame: torch.Tensor, *, tokenizer: Any = None, diffusion: Any = None,
              generator: GeneratorLike = None, levels: Callable[[], torch.Tensor] | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(frame', level (B,), clean) for a generated `frame` (B, C, H, W): `clean` is frame' before
        the context noise (after the round trip), None when no noise was drawn. No gradient flows.

        levels: draws per-frame noise levels (B,) after the round trip (training's U{0..max});
            without it every frame gets `noise_t`.
        """
        with torch.no_grad():
            new = frame.detach()
            if self.pixel_roundtrip:
                new = pixel_roundtrip(tokenizer, new, generator)
            drawn = levels is not None
            if drawn:
                levels = levels()
            else:
                levels = torch.full((new.shape[0],), self.noise_t, dtype=torch.long, device=new.device)
            # drawn levels always consume their noise, so the stream does not depend on the draw
            if drawn or self.noise_t > 0:
                if diffusion is None:
                    raise ValueError("context noise needs the training diffusion (its noise table)")
                t = levels.to(new.device)
                noised = diffusion.q_sample(new, t, noise=randn_like(new, generator))
                clean, new = new, torch.where((t > 0).view(-1, *([1] * (new.ndim - 1))), noised, new)  # 0 = clean
            else:
                clean = None
        return new, levels, clean


def pixel_roundtrip(tokenizer: Any, latents: torch.Tensor, generator: GeneratorLike) -> torch.Tensor:
    """decode -> clamp to [-1, 1] -> encode; per-sample generators keep samples independent."""
    images = tokenizer.decode(latents).clamp(-1, 1)
    if generator is None or isinstance(generator, torch.Generator):
        out = tokenizer.encode(images, generator=generator)
    else:
        out = torch.cat([tokenizer.encode(images[i : i + 1], generator=g) for i, g in enumerate(generator)])
    out = out.to(device=latents.device, dtype=latents.dtype)
    if out.shape != latents.shape:
        raise ValueError(
            f"pixel_roundtrip: re-encoded latents have shape {tuple(out.shape)}, expected {tuple(latents.shape)}; "
            "is the tokenizer the one the latents came from?"
        )
    return out


def wrapped_modules(model: Any):
    """The model and the modules DDP/FSDP-style wrappers hold in `.module` (at most 3 levels)."""
    target = model
    for _ in range(3):
        yield target
        target = getattr(target, "module", None)
        if target is None:
            return


def predicts_residual(model: Any) -> bool:
    """Whether the model (or a wrapped `.module`) predicts x0 as a residual on the last context frame."""
    for target in wrapped_modules(model):
        config = getattr(target, "config", None)
        if config is not None and hasattr(config, "x0_residual"):
            return bool(config.x0_residual)
    return False


def condition(model: Any, x_cond: torch.Tensor, y: torch.Tensor, rel_t: torch.Tensor, **kwargs) -> Any:
    """`model.condition(x_cond, y, rel_t, **kwargs)` of the model or the module a wrapper holds (DDP's
    `.module`): what its forward takes as `cond`, built once per target frame.

    kwargs: `context_noise_level`, `last_frame` (see `CDiT.condition`).
    """
    for target in wrapped_modules(model):
        build = getattr(target, "condition", None)
        if callable(build):
            return build(x_cond, y, rel_t, **kwargs)
    raise TypeError(f"{type(model).__name__} has no condition(x_cond, y, rel_t, ...): the world model builds "
                    "the `cond` its forward takes with it (arforcing.models.CDiT.condition)")


class ContextWindow:
    """The last K frames (B, K, C, H, W), oldest first, with their noise levels (B, K).

    `levels` is None for models without a context-noise embedding (nothing to tell them).
    `residual_frame` (B, C, H, W) is the last frame as it was before its context noise, the frame
    an x0-residual model adds its output to (= frames[:, -1] when that frame is clean).
    `push` returns a new window; the frames of the old one are not modified.
    """

    def __init__(self, frames: torch.Tensor, levels: torch.Tensor | None = None,
                 residual_frame: torch.Tensor | None = None):
        if frames.ndim != 5:
            raise ValueError(f"context frames: expected (B, K, C, H, W), got shape {tuple(frames.shape)}")
        if residual_frame is not None and residual_frame.shape != frames[:, -1].shape:
            raise ValueError(f"residual_frame: expected shape {tuple(frames[:, -1].shape)}, "
                             f"got {tuple(residual_frame.shape)}")
        self.frames = frames
        self.levels = levels
        self._clean_last = residual_frame  # None: frames[:, -1] is clean

    @property
    def residual_frame(self) -> torch.Tensor:
        return self.frames[:, -1] if self._clean_last is None else self._clean_last

    @classmethod
    def ground_truth(cls, frames: torch.Tensor, noise_levels: bool = False) -> "ContextWindow":
        """A window of observed frames (level 0); `noise_levels` keeps a (B, K) level tensor."""
        b, k = frames.shape[:2]
        levels = torch.zeros(b, k, dtype=torch.long, device=frames.device) if noise_levels else None
        return cls(frames, levels)

    def push(self, frame: torch.Tensor, level: torch.Tensor | None = None,
             clean: torch.Tensor | None = None) -> "ContextWindow":
        """Drop the oldest frame, append `frame` (B, C, H, W) detached, with `level` (B,) and the
        frame before its context noise, `clean` (None: `frame` is clean)."""
        frames = torch.cat([self.frames[:, 1:], frame.detach().to(self.frames.dtype).unsqueeze(1)], dim=1)
        clean = None if clean is None else clean.detach().to(self.frames.dtype)
        levels = self.levels
        if levels is not None:
            if level is None:
                level = torch.zeros(frames.shape[0], dtype=levels.dtype, device=levels.device)
            levels = torch.cat([levels[:, 1:], level.to(levels).view(-1, 1)], dim=1)
        return ContextWindow(frames, levels, clean)

    def condition(self, model: Any, y: torch.Tensor, rel_t: torch.Tensor) -> Any:
        """`model`'s conditioning (`condition`) for the frame after this window: its frames, their
        levels when the window keeps them and, for a model that predicts x0 on the last frame
        (`predicts_residual`), that frame before its context noise."""
        last = self._clean_last if predicts_residual(model) else None
        return condition(model, self.frames, y, rel_t, context_noise_level=self.levels, last_frame=last)
