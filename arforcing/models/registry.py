"""Named CDiT sizes: NWM's four (XL/L/B/S, patch 2) plus small ones for CPU work.

`CDiT_models[name](**kwargs)` builds a model as NWM's registry does, e.g.
`CDiT_models["CDiT-XL/2"](context_size=4, input_size=28, in_channels=4)`.
"""

from __future__ import annotations

from typing import Callable

from arforcing.models.cdit import CDiT, CDiTConfig

# name -> architecture fields; everything else (input_size, context_size, ...) comes from kwargs.
CDIT_SIZES: dict[str, dict] = {
    "CDiT-XL/2": dict(depth=28, hidden_size=1152, num_heads=16, patch_size=2),
    "CDiT-L/2": dict(depth=24, hidden_size=1024, num_heads=16, patch_size=2),
    "CDiT-B/2": dict(depth=12, hidden_size=768, num_heads=12, patch_size=2),
    "CDiT-S/2": dict(depth=12, hidden_size=384, num_heads=6, patch_size=2),
    # Ours, for CPU training/tests (not in NWM): "tiny" (6.5M params at 28x28, 4 context) and "nano"
    # (the size of the NWM reference fixture: 0.30M params at 8x8, 0.36M at 28x28).
    "CDiT-T/2": dict(depth=6, hidden_size=192, num_heads=3, patch_size=2),
    "CDiT-N/2": dict(depth=2, hidden_size=64, num_heads=4, patch_size=2),
    # "mini", patch 8: the embedded world's CPU base model (docs/RESULTS.md, base-model recipe; 1.12M params
    # at 32x32 pixels, 4 context frames, learn_sigma=False; meant for x0_residual=True).
    "CDiT-M/8": dict(depth=2, hidden_size=128, num_heads=4, patch_size=8),
    # the same "mini" body at patch 2, for 8x8 latents (a learned 4x8x8 VAE latent of 32 px frames):
    # 16 tokens per frame, as M/8 has on 32 px pixels
    "CDiT-M/2": dict(depth=2, hidden_size=128, num_heads=4, patch_size=2),
    # Coarser patches of the small sizes: 64 tokens instead of 256 at 32x32 (about 4x cheaper on a CPU);
    # "Q" (depth 4, width 128) is the size the demo was first budgeted with (benchmarks/RESULTS.md, Demo).
    "CDiT-T/4": dict(depth=6, hidden_size=192, num_heads=3, patch_size=4),
    "CDiT-N/4": dict(depth=2, hidden_size=64, num_heads=4, patch_size=4),
    "CDiT-Q/4": dict(depth=4, hidden_size=128, num_heads=4, patch_size=4),
    "CDiT-Q/8": dict(depth=4, hidden_size=128, num_heads=4, patch_size=8),
}


def model_config(name: str, **kwargs) -> CDiTConfig:
    """The full `CDiTConfig` of a registered size with the given non-architecture kwargs."""
    if name not in CDIT_SIZES:
        raise ValueError(f"unknown CDiT model {name!r}; registered: {sorted(CDIT_SIZES)}")
    clash = sorted(set(kwargs) & set(CDIT_SIZES[name]))
    if clash:
        raise TypeError(f"{name} fixes {clash}; build CDiT(...) directly for a custom architecture")
    return CDiTConfig.from_dict({**CDIT_SIZES[name], **kwargs}, source=name)


def size_name(config: CDiTConfig) -> str | None:
    """The registered name whose architecture `config` has (mlp_ratio 4), or None."""
    if config.mlp_ratio != 4.0:
        return None
    for name, arch in CDIT_SIZES.items():
        if all(getattr(config, key) == value for key, value in arch.items()):
            return name
    return None


def _factory(name: str) -> Callable[..., CDiT]:
    def build(generator=None, **kwargs) -> CDiT:
        return CDiT(**model_config(name, **kwargs).to_dict(), generator=generator)

    build.__name__ = name.replace("-", "_").replace("/", "_")
    build.__doc__ = f"Build {name} ({CDIT_SIZES[name]}); kwargs: the other CDiT arguments."
    return build


CDiT_models: dict[str, Callable[..., CDiT]] = {name: _factory(name) for name in CDIT_SIZES}
