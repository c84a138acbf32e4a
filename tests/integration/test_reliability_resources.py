"""Sizes that cannot fit are refused before the run starts, with the estimate and the fields to change."""

from __future__ import annotations

import pytest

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
