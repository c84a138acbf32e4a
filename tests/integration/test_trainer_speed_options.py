"""The trainer's speed options: `optim.fused` (AdamW's fused kernel) and `train.compile` (torch.compile).

Both change how a step is computed, never what a run stores: checkpoints keep the same files and
state_dict keys, and a fused run resumes bit-exactly like a default one.
"""

from __future__ import annotations

import shutil

import pytest
import torch
from safetensors.torch import load_file

from test_trainer import make_toy_run, toy_config, toy_model, weights  # this folder is on sys.path

from arforcing.config import Config, ConfigError, apply_overrides
from arforcing.training.checkpoint import resolve_checkpoint
from arforcing.training.logging import read_metrics

TIMING_KEYS = {"step_time_s", "samples_per_s", "frames_per_s"}


def deterministic(records):
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]


def test_speed_options_default_off_and_are_type_checked():
    cfg = Config()
    assert cfg.optim.fused is False and cfg.train.compile is False
    cfg = apply_overrides(Config(), ["optim.fused=true", "train.compile=true"])
    assert cfg.optim.fused is True and cfg.train.compile is True
    for bad in ("optim.fused=1", "train.compile=fast"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            apply_overrides(Config(), [bad])


def test_fused_adamw_trains_and_resumes_bitwise(tmp_path):
    config = lambda steps: toy_config("parallel", steps=steps, optim__fused=True, checkpoint__every=2,  # noqa: E731
                                      log__tensorboard=False)
    ref = make_toy_run(tmp_path / "ref", config(6))
    ref.fit()
    assert ref.optimizer.defaults["fused"] is True
    before = weights(toy_model())
    assert any(not torch.equal(before[k], v) for k, v in weights(ref.model).items()), "fused AdamW changed nothing"

    out = tmp_path / "resumed"
    make_toy_run(out, config(3)).fit()  # stops after step 3; the checkpoint is step 3
    resumed = make_toy_run(out, config(6))  # train.max_steps may change on resume
    resumed.fit()
    assert resumed.resumed_from is not None and resumed.optimizer.defaults["fused"] is True
    assert deterministic(read_metrics(out / "metrics.jsonl")) == deterministic(read_metrics(tmp_path / "ref" /
                                                                                            "metrics.jsonl"))
    for module in ("model", "ema"):
        a = ref.model if module == "model" else ref.ema.module
        b = resumed.model if module == "model" else resumed.ema.module
        for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
            assert ka == kb and torch.equal(va, vb), f"{module}.{ka} differs after resume"
    # the same optimizer, another kernel: a default run ends within float rounding of the fused one
    plain = make_toy_run(tmp_path / "plain", toy_config("parallel", steps=6, log__tensorboard=False))
    plain.fit()
    for k, v in weights(plain.model).items():
        torch.testing.assert_close(weights(ref.model)[k], v, rtol=1e-4, atol=1e-5)


def _compile_unavailable() -> str | None:
    if not torch._dynamo.is_dynamo_supported():
        return f"torch.compile is not supported on this Python/platform (torch {torch.__version__})"
    if not any(shutil.which(cxx) for cxx in ("g++", "c++", "clang++")):
        return "torch.compile's CPU backend (inductor) needs a C++ compiler and none is on PATH"
    return None


@pytest.mark.slow  # ~1 min: compiling the forward and backward dominates
@pytest.mark.skipif(_compile_unavailable() is not None, reason=str(_compile_unavailable()))
def test_compiled_training_saves_the_eager_state_dict_keys(tmp_path):
    cfg = toy_config("parallel", steps=2, train__compile=True, log__tensorboard=False)
    trainer = make_toy_run(tmp_path, cfg)
    trainer.fit()
    assert trainer.wrapped._compiled_call_impl is not None  # the step really ran compiled
    assert trainer.ema.module._compiled_call_impl is None  # the EMA copy stays eager
    expected = set(toy_model().state_dict())
    latest = resolve_checkpoint(tmp_path)
    for name in ("model", "ema"):
        keys = set(load_file(str(latest / f"{name}.safetensors")))
        assert keys == expected, f"{name}: {sorted(keys ^ expected)[:5]}"
    assert set(trainer.model.state_dict()) == expected
    # an eager run (another config: allowed here) resumes the compiled run's checkpoint
    resumed = make_toy_run(tmp_path, toy_config("parallel", steps=3, log__tensorboard=False),
                           allow_config_change=True)
    assert resumed.fit().step == 3
