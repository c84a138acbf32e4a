"""Checkpoint I/O: NWM .pth.tar import (prefixes, EMA, pickles), our safetensors format, the CLI."""

import argparse
import json

import pytest
import torch
from toys import perturbed_cdit, predict

from arforcing.cli import main
from arforcing.models import CDiT_models
from arforcing.models.checkpoint import (
    CheckpointMismatchError, infer_config, load_model, load_nwm_checkpoint, save_model, strip_prefixes,
)
from arforcing.utils.artifacts import CheckpointError

KW = dict(input_size=8, context_size=3, in_channels=4)


class _Opaque:
    """A class torch's weights_only unpickler does not allow (stands in for e.g. an OmegaConf config)."""


def _model(seed):
    return perturbed_cdit(seed, **KW)


def _nwm_file(tmp_path, args=None, prefix="module.", ema_prefix="_orig_mod.", extra=None):
    model, ema = _model(0), _model(1)
    opt = torch.optim.AdamW(model.parameters(), lr=8e-5)
    ckpt = {
        "model": {prefix + k: v for k, v in model.state_dict().items()},
        "ema": {ema_prefix + k: v for k, v in ema.state_dict().items()},
        "opt": opt.state_dict(),
        "args": args if args is not None else argparse.Namespace(model="CDiT-N/2", context_size=3, image_size=64),
        "epoch": 3, "train_steps": 1234, **(extra or {}),
    }
    path = tmp_path / "0001234.pth.tar"
    torch.save(ckpt, path)
    return path, model, ema


def _inputs():
    g = torch.Generator().manual_seed(5)
    return (torch.randn(2, 4, 8, 8, generator=g), torch.tensor([3, 800]), torch.rand(2, 3, generator=g),
            torch.randn(2, 3, 4, 8, 8, generator=g), torch.tensor([0.25, -0.5]))


def _same(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_import_nwm_ema_by_default_with_prefixes(tmp_path):
    path, model, ema = _nwm_file(tmp_path)
    loaded, config, info = load_nwm_checkpoint(path)
    assert _same(loaded, ema) and not _same(loaded, model)
    assert config == CDiT_models["CDiT-N/2"](**KW).config
    assert info["train_steps"] == 1234 and info["epoch"] == 3 and info["weights"] == "ema"
    raw, _, _ = load_nwm_checkpoint(path, which="model")
    assert _same(raw, model)
    with torch.no_grad():
        torch.testing.assert_close(predict(loaded, *_inputs()), predict(ema, *_inputs()), atol=0, rtol=0)


def test_config_from_args_dict_and_from_shapes(tmp_path):
    path, _, ema = _nwm_file(tmp_path, args={"model": "CDiT-N/2", "context_size": 3, "image_size": 64},
                             prefix="", ema_prefix="module._orig_mod.")
    assert _same(load_nwm_checkpoint(path)[0], ema)
    sd = strip_prefixes(ema.state_dict())
    assert infer_config(sd) == ema.config  # no args: everything from the tensor shapes
    with pytest.raises(CheckpointError, match="give num_heads"):
        infer_config({**sd, "blocks.2.mlp.fc1.weight": sd["blocks.0.mlp.fc1.weight"]})  # depth 3: no size


def test_args_disagreeing_with_weights_is_refused_with_key_lists(tmp_path):
    path, _, _ = _nwm_file(tmp_path, args={"model": "CDiT-N/2", "context_size": 5, "image_size": 64})
    with pytest.raises(CheckpointMismatchError) as err:
        load_nwm_checkpoint(path)
    assert "pos_embed: (4, 16, 64) vs (6, 16, 64)" in str(err.value)


def test_mismatch_lists_missing_unexpected_and_mis_shaped(tmp_path):
    model = _model(0)
    sd = dict(model.state_dict())
    del sd["blocks.1.attn.qkv.bias"]
    sd["blocks.0.extra.weight"] = torch.zeros(2)
    sd["final_layer.linear.bias"] = torch.zeros(7)
    path = tmp_path / "bad.pth.tar"
    torch.save({"ema": sd, "model": sd, "args": {"model": "CDiT-N/2", "context_size": 3, "image_size": 64}}, path)
    with pytest.raises(CheckpointMismatchError) as err:
        load_nwm_checkpoint(path)
    msg = str(err.value)
    assert str(path) in msg
    assert "missing keys (1):\n    blocks.1.attn.qkv.bias" in msg
    assert "unexpected keys (1):\n    blocks.0.extra.weight" in msg
    assert "final_layer.linear.bias: (7,) vs (32,)" in msg
    assert err.value.missing == ["blocks.1.attn.qkv.bias"]


def test_unsafe_pickle_needs_explicit_opt_in(tmp_path):
    path, _, ema = _nwm_file(tmp_path, extra={"logger_state": _Opaque()})
    with pytest.raises(CheckpointError, match="allow_unsafe_pickle=True .CLI: --trust-pickle"):
        load_nwm_checkpoint(path)
    assert _same(load_nwm_checkpoint(path, allow_unsafe_pickle=True)[0], ema)
    out = tmp_path / "ours"
    assert main(["model", "import-nwm", str(path), "--out", str(out)]) == 2
    assert not out.exists()
    assert main(["model", "import-nwm", str(path), "--out", str(out), "--trust-pickle"]) == 0
    assert _same(load_model(out)[0], ema)


def test_save_load_round_trip_with_and_without_ema(tmp_path):
    model, ema = _model(2), _model(3)
    d = save_model(tmp_path / "m", model, ema=ema, metadata={"step": 7})
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "ema.safetensors", "model.safetensors"]
    got, config = load_model(d)
    assert _same(got, ema) and config == model.config
    assert _same(load_model(d / "model.safetensors", which="model")[0], model)
    raw = json.loads((d / "config.json").read_text())
    assert raw["model"] == "CDiT-N/2" and raw["metadata"] == {"step": 7} and raw["kwargs"]["context_size"] == 3
    # re-saving without EMA removes the stale one; which="ema" then refuses instead of guessing
    save_model(d, model)
    assert not (d / "ema.safetensors").exists()
    with pytest.raises(CheckpointError, match="without EMA weights"):
        load_model(d)
    assert _same(load_model(d, which="model")[0], model)
    assert not list(d.glob(".*.tmp"))  # atomic writes leave no temporaries


def test_save_refuses_weights_not_matching_config(tmp_path):
    other = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, in_channels=4)
    with pytest.raises(CheckpointMismatchError, match="pos_embed"):
        save_model(tmp_path / "m", other, config=_model(0).config)
    assert not (tmp_path / "m" / "config.json").exists()


def test_load_model_bad_config_names_field(tmp_path):
    d = save_model(tmp_path / "m", _model(0))
    raw = json.loads((d / "config.json").read_text())
    raw["kwargs"]["hidden"] = 3
    (d / "config.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="unknown CDiT argument.*'hidden'"):
        load_model(d, which="model")
    with pytest.raises(FileNotFoundError, match="not an arforcing run or model directory"):
        load_model(tmp_path)


def test_cli_import_and_info(tmp_path, capsys):
    path, model, ema = _nwm_file(tmp_path)
    out = tmp_path / "imported"
    assert main(["model", "import-nwm", str(path), "--out", str(out)]) == 0
    got, config = load_model(out)  # EMA by default; the imported weights ARE the EMA
    assert _same(got, ema) and _same(load_model(out, which="model")[0], ema)
    assert main(["model", "import-nwm", str(path), "--out", str(out)]) == 2  # no silent overwrite
    assert "--force" in capsys.readouterr().err
    assert main(["model", "import-nwm", str(path), "--out", str(out), "--weights", "model", "--force"]) == 0
    assert _same(load_model(out, which="model")[0], model)
    capsys.readouterr()

    assert main(["model", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    n_params = sum(p.numel() for p in model.parameters())
    assert info["n_params"] == n_params and info["model"] == "CDiT-N/2" and info["ema_file"] is None
    assert info["size_bytes"] == sum(p.stat().st_size for p in out.iterdir())
    assert info["metadata"]["imported_from_nwm"]["train_steps"] == 1234

    assert main(["model", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert f"parameters:  {n_params:,}" in text and "format:      nwm" in text and "context_size=3" in text
    assert main(["model", "info", str(tmp_path / "nope")]) == 2
