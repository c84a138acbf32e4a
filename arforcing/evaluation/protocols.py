"""Named evaluation protocols: one flag for every setting a published evaluation used.

`--protocol nwm` on `eval visual` / `eval plan` / `eval closed-loop` sets what NWM's public
scripts do (`isolated_nwm_infer.py`, `planning_eval.py` in facebookresearch/nwm):

- sampler: `create_diffusion("250")` + `p_sample_loop`, i.e. 250-step ancestral DDPM, no x0 clip;
- actions: the deltas of normalised cumulative poses its eval dataset feeds (`nwm_compat`);
  planning searches NWM's own parameterisation (`nwm`) with its CEM sizes (120 samples, top 5,
  3 repeats, 1 optimisation step);
- context: every generated frame is decoded, clamped and re-encoded (`--pixel-roundtrip`);
- goals per observation: 1. NWM passes `goals_per_obs=4` to its `EvalDataset`, which ignores it
  when an eval index is given, so each index entry is generated once;
- precision: the model runs under `torch.autocast(bfloat16)` on CUDA (fp32 on a CPU, where
  NWM's scripts do not run).

A flag given explicitly on the command line wins over the protocol; the resolved settings, with
what was overridden, are printed and recorded with the model's identity in the output JSON.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field, replace
from typing import Any, Callable

# The eval commands' own defaults (what a flag left out means without a protocol).
DEFAULTS: dict[str, dict[str, Any]] = {
    "visual": {"sampler": "ddim", "steps": "10", "actions": "train", "pixel_roundtrip": False,
               "clip_denoised": False, "goals_per_obs": None, "precision": "fp32"},
    "plan": {"sampler": "ddim", "steps": "10", "pixel_roundtrip": False, "clip_denoised": False,
             "param": "nwm", "candidates": 120, "elites": 5, "repeats": 3, "iters": 1, "precision": "fp32"},
}
DEFAULTS["closed-loop"] = DEFAULTS["plan"]

_NWM_SAMPLING = {"sampler": "ddpm", "steps": "250", "pixel_roundtrip": True, "clip_denoised": False,
                 "precision": "bf16"}
PROTOCOLS: dict[str, dict[str, dict[str, Any]]] = {
    "nwm": {
        "visual": {**_NWM_SAMPLING, "actions": "nwm_compat", "goals_per_obs": 1},
        "plan": {**_NWM_SAMPLING, "param": "nwm", "candidates": 120, "elites": 5, "repeats": 3, "iters": 1},
    },
}
PROTOCOLS["nwm"]["closed-loop"] = PROTOCOLS["nwm"]["plan"]


@dataclass(frozen=True)
class ResolvedProtocol:
    """The settings a command runs with. `overridden` lists flags given explicitly against the
    protocol; `notes` says where a setting could not be honoured (bf16 without CUDA)."""

    name: str
    command: str
    device: str
    settings: dict[str, Any]
    overridden: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def record(self) -> dict:
        return {"name": self.name, "command": self.command, "device": self.device, "settings": dict(self.settings),
                "overridden": dict(self.overridden), "notes": list(self.notes)}

    def describe(self) -> str:
        cells = ", ".join(f"{k}={v}" for k, v in self.settings.items())
        extra = "".join(f"; {k} given explicitly (protocol: {v})" for k, v in self.overridden.items())
        notes = "".join(f"; {n}" for n in self.notes)
        return f"protocol {self.name} ({self.command}, device {self.device}): {cells}{extra}{notes}"


def resolve_device(name: str) -> str:
    """`auto` -> 'cuda' when a GPU is visible, else 'cpu'; other names are passed through."""
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_protocol(name: str | None, command: str, given: dict[str, Any], device: str) -> ResolvedProtocol:
    """Settings of `command` from the protocol `name` (None: the command's defaults) and the flags
    the user gave (`given`: flag -> value, None where left out). `device` is already resolved."""
    if command not in DEFAULTS:
        raise ValueError(f"no protocol settings for command {command!r}; expected one of {sorted(DEFAULTS)}")
    if name is not None and name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; known: {', '.join(sorted(PROTOCOLS))}")
    base = dict(DEFAULTS[command])
    wanted = PROTOCOLS[name][command] if name else {}
    base.update(wanted)
    overridden, settings = {}, {}
    for key, value in base.items():
        if given.get(key) is not None:
            if key in wanted and given[key] != wanted[key]:
                overridden[key] = wanted[key]
            value = given[key]
        settings[key] = value
    notes = []
    if settings["precision"] == "bf16" and not str(device).startswith("cuda"):
        settings["precision"] = "fp32"
        notes.append(f"bf16 autocast runs on CUDA only, so fp32 on {device}")
    return ResolvedProtocol(name or "default", command, str(device), settings, overridden, tuple(notes))


def autocast_context(precision: str, device: str):
    """`torch.autocast` for bf16 on CUDA, else a no-op context."""
    import torch

    if precision == "bf16" and str(device).startswith("cuda"):
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _float_outputs(out: Any) -> Any:
    import torch

    if isinstance(out, torch.Tensor) and out.is_floating_point():
        return out.float()
    if isinstance(out, tuple):
        return tuple(_float_outputs(o) for o in out)
    return out


def under_autocast(fn: Callable, precision: str, device: str) -> Callable:
    """`fn` run under `autocast_context`; floating tensor outputs come back as float32."""
    if precision != "bf16" or not str(device).startswith("cuda"):
        return fn

    def wrapped(*args, **kwargs):
        with autocast_context(precision, device):
            return _float_outputs(fn(*args, **kwargs))

    return wrapped


class ProtocolPredictor:
    """A visual-evaluation predictor that generates under the protocol's precision and reports
    the protocol with its identity (so it lands in the output JSON)."""

    def __init__(self, predictor: Any, resolved: ResolvedProtocol) -> None:
        self._inner, self.protocol = predictor, resolved
        precision = resolved.settings["precision"]
        self.predict_time = under_autocast(predictor.predict_time, precision, resolved.device)
        self.rollout = under_autocast(predictor.rollout, precision, resolved.device)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def identity(self) -> dict:
        return {**self._inner.identity(), "precision": self.protocol.settings["precision"],
                "protocol": self.protocol.record()}


def protocol_planning_model(model: Any, resolved: ResolvedProtocol) -> Any:
    """A `PlanningModel` whose predictions run under the protocol's precision, identity extended."""
    precision = resolved.settings["precision"]
    return replace(model, predict=under_autocast(model.predict, precision, resolved.device),
                   identity={**model.identity, "precision": precision, "protocol": resolved.record()})
