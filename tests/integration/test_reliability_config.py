"""Config values a run cannot use are refused at validation, naming the field, before any run
directory is created (world model and policy training alike)."""

from __future__ import annotations

from pathlib import Path

import pytest

from test_trainer import SMOKE  # noqa: E402

from arforcing.cli import main
from arforcing.config import ConfigError, load_config

POLICY = Path(__file__).resolve().parents[2] / "configs" / "policies" / "gnm_world.yaml"


@pytest.mark.parametrize("override, field", [
    ("optim.betas=[1.5, 0.9]", r"optim\.betas .*beta1 = 1\.5: expected a value in \[0, 1\)"),
    ("optim.betas=[0.9, -0.1]", r"optim\.betas .*beta2 = -0\.1"),
    ("checkpoint.keep_every=-1", r"checkpoint\.keep_every = -1: expected an integer >= 0"),
    ("data.cache_frames=-5", r"data\.cache_frames = -5: expected an integer >= 0"),
    ("train.num_threads=-2", r"train\.num_threads = -2: expected an integer >= 0"),
    ("data.num_workers=-1", r"data\.num_workers = -1"),
    ("data.traj_stride=0", r"data\.traj_stride = 0: expected a positive integer"),
    ("data.goals_per_obs=1000000", r"data\.goals_per_obs = 1000000: at most 4096"),
    ("data.datasets=[]", r"data\.datasets is empty"),
])
def test_a_value_the_run_cannot_use_names_its_field(override, field):
    with pytest.raises(ConfigError, match=field):
        load_config(SMOKE, [override])


def test_bad_betas_are_refused_before_the_run_directory_exists(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--config", str(SMOKE), "--out", str(out), "optim.betas=[1.5, 0.9]"]) == 2
    err = capsys.readouterr().err
    assert "optim.betas" in err and "Traceback" not in err and not out.exists()


@pytest.mark.parametrize("override, field", [
    ("train.batch_size=0", r"train\.batch_size = 0: expected a positive integer"),
    ("train.max_steps=-2", r"train\.max_steps = -2: expected a positive integer"),
    ("checkpoint.keep_every=-1", r"checkpoint\.keep_every = -1"),
    ("optim.betas=[1.5, 0.9]", r"optim\.betas"),
    ("data.datasets=[..]", r"dataset name '\.\.'"),
])
def test_policy_train_refuses_what_it_cannot_run(tmp_path, capsys, override, field):
    import re

    out = tmp_path / "run"
    assert main(["policy", "train", "--config", str(POLICY), "--out", str(out), "data.root=/nonexistent",
                 override]) == 2
    err = capsys.readouterr().err
    assert re.search(field, err) and "Traceback" not in err and "checkpoint None" not in err, err
    assert not out.exists()


def test_batches_refuse_a_zero_batch_size_by_name():
    from arforcing.training.batches import ResumableBatches

    with pytest.raises(ValueError, match=r"train\.batch_size = 0"):
        ResumableBatches(list(range(8)), 0, seed=0)
