"""Policy training on a tiny embedded world: the loss falls, runs resume exactly, the CLI works."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from arforcing.policies.train import train_policy
from arforcing.policies.train_config import ConfigError, PolicyTrainConfig, policy_train_config_from_dict

DATASET = "world_office"


def tiny_config(root, size="gnm-tiny", steps=40, **sections) -> PolicyTrainConfig:
    data = {"policy": {"size": size}, "data": {"root": str(root), "datasets": [DATASET]},
            "train": {"max_steps": steps, "batch_size": 8, "device": "cpu"},
            "optim": {"lr": 3e-3}, "checkpoint": {"every": 1000}, "log": {"progress": False}}
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return policy_train_config_from_dict(data)


def _losses(run):
    return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_tiny_gnm_loss_falls(smoke_world, tmp_path):
    result = train_policy(tiny_config(smoke_world, steps=60), tmp_path / "gnm")
    losses = _losses(tmp_path / "gnm")
    assert result.step == 60 and len(losses) == 60
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    from arforcing.policies.checkpoint import load_policy

    model, config, directory = load_policy(tmp_path / "gnm")  # the run's latest EMA weights
    assert config.kind == "gnm" and directory.name == "step_00000060" and not model.training


@pytest.mark.slow  # ~25 s on a 2-core VM: five EfficientNet passes per sample
def test_tiny_nomad_loss_falls(smoke_world, tmp_path):
    cfg = tiny_config(smoke_world, "nomad-tiny", steps=40, optim={"optimizer": "adamw", "lr": 3e-3})
    train_policy(cfg, tmp_path / "nomad")
    losses = _losses(tmp_path / "nomad")
    assert np.mean(losses[-10:]) < 0.8 * np.mean(losses[:10])


def test_nomad_trains_a_few_steps(smoke_world, tmp_path):
    result = train_policy(tiny_config(smoke_world, "nomad-tiny", steps=2), tmp_path / "nomad")
    record = json.loads((tmp_path / "nomad" / "metrics.jsonl").read_text().splitlines()[-1])
    assert result.step == 2 and np.isfinite(record["loss"]) and record["dist_loss"] >= 0


def test_resume_continues_exactly(smoke_world, tmp_path):
    full = train_policy(tiny_config(smoke_world, steps=12), tmp_path / "full")
    part = tiny_config(smoke_world, steps=6, checkpoint={"every": 3})
    train_policy(part, tmp_path / "resumed")
    again = train_policy(tiny_config(smoke_world, steps=12, checkpoint={"every": 3}), tmp_path / "resumed")
    assert again.step == 12
    assert _losses(tmp_path / "resumed") == pytest.approx(_losses(tmp_path / "full"), rel=1e-5)
    from safetensors.torch import load_file

    a = load_file(str(full.checkpoint / "ema.safetensors"))
    b = load_file(str(again.checkpoint / "ema.safetensors"))
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_resume_refuses_another_architecture(smoke_world, tmp_path):
    train_policy(tiny_config(smoke_world, steps=2), tmp_path / "run")
    other = tiny_config(smoke_world, steps=4, policy={"fields": {"len_traj_pred": 2}})
    with pytest.raises(ValueError, match="different policy architecture"):
        train_policy(other, tmp_path / "run")


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="unknown field train.stepz"):
        policy_train_config_from_dict({"train": {"stepz": 3}})
    with pytest.raises(ConfigError, match="optim.schedule"):
        policy_train_config_from_dict({"optim": {"schedule": "linear"}})
    with pytest.raises(ValueError, match="unknown field"):
        from arforcing.policies.registry import get_policy_config

        get_policy_config("gnm-cpu", widht=3)


def test_cli_train_and_import(smoke_world, tmp_path, capsys):
    from arforcing.cli import main

    cfg = tmp_path / "p.yaml"
    cfg.write_text(f"policy: {{size: gnm-tiny}}\ndata: {{root: {smoke_world}, datasets: [{DATASET}]}}\n"
                   "train: {max_steps: 3, batch_size: 4, device: cpu}\nlog: {progress: false}\n")
    assert main(["policy", "train", "--config", str(cfg), "--out", str(tmp_path / "run")]) == 0
    assert "step 3/3" in capsys.readouterr().out
    assert main(["policy", "train", "--config", str(cfg), "--out", str(tmp_path / "run"), "train.max_steps=5"]) == 0
    assert len(_losses(tmp_path / "run")) == 5
    assert main(["policy", "info", str(tmp_path / "run")]) == 0
    assert '"kind": "gnm"' in capsys.readouterr().out
    assert main(["policy", "import", str(tmp_path / "missing.pth"), "--kind", "gnm", "--out", str(tmp_path / "x")]) == 2
    assert "missing.pth" in capsys.readouterr().err


def test_world_policy_configs_match_the_files(smoke_world):
    from arforcing.demo.policies import world_policy_config, world_training_envs
    from arforcing.policies.train_config import load_policy_train_config

    assert world_training_envs(smoke_world) == [DATASET]
    for kind in ("gnm", "nomad"):
        from_file = load_policy_train_config(Path(__file__).resolve().parents[2] / "configs" / "policies" / f"{kind}_world.yaml",
                                             [f"data.root={smoke_world}", "train.max_steps=3000"])
        built = world_policy_config(kind, smoke_world, [DATASET], steps=3000)
        for section in ("policy", "loss", "optim", "data"):
            assert getattr(built, section) == getattr(from_file, section), (kind, section)
