"""Build the trainer's components from a `Config`: model, diffusion, initial weights, data.

Kept apart from the loop so the trainer itself never imports a concrete model or dataset; tests
and benchmarks construct their own components and call `Trainer` directly.
"""

from __future__ import annotations

from typing import Any

import torch
from arforcing.assemble import build_diffusion, build_model
from arforcing.config import Config


def _fill_new_modules(state: dict[str, torch.Tensor], model: torch.nn.Module, source: str) -> dict:
    """Add the keys of options NWM lacks (the zero-initialised context-noise embedder) from `model`."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    if missing and all(k.startswith("context_noise_embedder.") for k in missing):
        return {**state, **{k: own[k] for k in missing}}
    return state


def load_init_state(cfg: Config, model: torch.nn.Module | None = None) -> dict[str, dict] | None:
    """{"model": state_dict, "ema": state_dict} for `cfg.init`, or None for a scratch start.

    ours: a checkpoint of this trainer (run dir, checkpoints/, latest or step dir) or a model
          directory written by `arforcing.models.checkpoint.save_model`: its model and EMA weights.
    nwm:  an NWM `.pth.tar`: its EMA weights become both the initial model and the EMA.
    `model` (the freshly built one) supplies weights for options the source lacks.
    """
    kind, path = cfg.init.kind, cfg.init.path
    if kind == "scratch":
        return None
    if kind == "ours":
        from arforcing.models.checkpoint import read_weights
        from arforcing.utils.artifacts import resolve

        source = resolve(path, ("cdit", "checkpoint"))  # digests verified, unreadable files named, by read_weights
        state = {"model": read_weights(source.weights("model"))}
        state["ema"] = read_weights(source.weights("ema")) if "ema" in source.files else dict(state["model"])
    elif kind == "nwm":
        from arforcing.models.checkpoint import load_nwm_checkpoint

        nwm_model, _, _ = load_nwm_checkpoint(path, which="ema")
        ema = {k: v.detach().clone() for k, v in nwm_model.state_dict().items()}
        state = {"model": ema, "ema": {k: v.clone() for k, v in ema.items()}}
    else:
        raise ValueError(f"init.kind = {kind!r}: expected scratch, ours or nwm")
    if model is not None:
        from arforcing.models.checkpoint import check_state_dict

        state = {k: _fill_new_modules(v, model, path) for k, v in state.items()}
        for key, weights in state.items():  # another model size: named here, not a load_state_dict traceback
            check_state_dict(model, weights, f"init.path = {path} ({key} weights; the run builds model.name = "
                                             f"{cfg.model.name})")
    return state


def build_components(cfg: Config) -> dict[str, Any]:
    """model, diffusion, dataset, tokenizer, encode_frames, init_state for `Trainer(cfg, ...)`."""
    from arforcing.training.data import build_dataset
    from arforcing.training.memory import check_training_memory

    check_training_memory(cfg)  # before anything is built: a run that cannot fit is refused, fields named
    model = build_model(cfg)
    data = build_dataset(cfg)
    return {"model": model, "diffusion": build_diffusion(cfg), "init_state": load_init_state(cfg, model), **data}
