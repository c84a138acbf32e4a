"""Sizes that cannot fit are refused before the run starts, with the estimate and the fields to change."""

from __future__ import annotations

import pytest

from test_reliability_weights import tiny  # noqa: F401  (the module-scoped tiny run)
from test_trainer import SMOKE  # noqa: E402

from arforcing.cli import main
from arforcing.config import ConfigError, load_config
from arforcing.training.memory import check_training_memory, estimate_training_memory


def test_a_run_beyond_the_memory_available_is_refused_naming_the_fields():
    cfg = load_config(SMOKE, ["objective.name=parallel", "data.goals_per_obs=4096", "train.batch_size=64"])
    with pytest.raises(ConfigError, match=r"(?s)needs at least .* GiB of memory, more than the 1\.00 GiB available "
                                          r"\(MemAvailable\).*activations \(.*GiB.*train\.batch_size.*data\.goals_per_obs \(now 4096\)"):
        check_training_memory(cfg, available=(2**30, "MemAvailable"))


def test_the_smoke_run_fits_and_the_estimate_grows_with_the_fields():
    small = estimate_training_memory(load_config(SMOKE))
    assert small.total < 2**30
    check_training_memory(load_config(SMOKE), available=(2**30, "MemAvailable"))
    more = estimate_training_memory(load_config(SMOKE, ["objective.name=parallel", "data.goals_per_obs=64"]))
    assert more.total > small.total


def test_the_train_command_refuses_before_writing_anything(tmp_path, capsys, monkeypatch):
    import arforcing.training.memory as memory

    monkeypatch.setattr(memory, "available_memory", lambda device: (2**20, "MemAvailable"))
    out = tmp_path / "run"
    assert main(["train", "--config", str(SMOKE), "--out", str(out), f"data.root={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert "needs at least" in err and "train.batch_size" in err and "Traceback" not in err and not out.exists()


def test_goals_per_obs_has_a_documented_cap(tmp_path, capsys):
    assert main(["train", "--config", str(SMOKE), "--out", str(tmp_path / "r"), "data.goals_per_obs=1000000"]) == 2
    assert "data.goals_per_obs = 1000000: at most 4096" in capsys.readouterr().err


def test_planning_beyond_the_memory_available_is_refused_naming_the_flags(tmp_path, capsys, monkeypatch, tiny):  # noqa: F811
    import arforcing.training.memory as memory

    root, run = tiny
    monkeypatch.setattr(memory, "available_memory", lambda device: (2**20, "MemAvailable"))
    code = main(["eval", "plan", "--checkpoint", str(run), "--data", str(root), "--dataset", "recon", "--split", "train",
                 "--index", "generate", "--cost", "latent", "--candidates", "1000", "--repeats", "3", "--horizons", "2",
                 "--out", str(tmp_path / "plan"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "3000 rollouts at once need at least" in err and "--max-batch" in err, err
    code = main(["eval", "visual", "--checkpoint", str(run), "--data", str(root), "--dataset", "recon",
                 "--batch-size", "100000", "--out", str(tmp_path / "eval")])
    err = capsys.readouterr().err
    assert code == 2 and "100000 rollouts at once" in err and "--batch-size" in err and "Traceback" not in err, err


def test_sampling_estimates_of_a_tiny_run_fit(tiny):  # noqa: F811
    _, run = tiny
    est = memory_estimate(run)
    assert 0 < est.total < 2**27


def memory_estimate(run):
    from arforcing.training.memory import estimate_sampling_memory

    return estimate_sampling_memory(run, rows=360, frames_per_row=8)
