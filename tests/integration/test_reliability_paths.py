"""Every name that becomes a path stays inside its root: dataset names, trajectory names, split
entries (one check, `arforcing.utils.paths`)."""

from __future__ import annotations

import os

import pytest

from test_trainer import SMOKE, write_nwm_dataset  # noqa: E402

from arforcing.cli import main
from arforcing.data.check import check_dataset
from arforcing.data.format import DataFormatError, DatasetPaths, read_split
from arforcing.utils.paths import PathEscapeError, check_component, child


@pytest.mark.parametrize("name", ["", ".", "..", "../x", "/abs", "a/b", "a\\b", " a", "a\0b"])
def test_a_name_must_be_one_component(name):
    with pytest.raises(PathEscapeError, match="trajectory"):
        check_component(name, "trajectory")


def test_a_link_that_leaves_the_root_is_refused(tmp_path):
    (tmp_path / "root").mkdir()
    (tmp_path / "outside").mkdir()
    (tmp_path / "root" / "inside").mkdir()
    (tmp_path / "root" / "away").symlink_to(tmp_path / "outside")
    (tmp_path / "root" / "here").symlink_to(tmp_path / "root" / "inside")
    assert child(tmp_path / "root", "here", "trajectory") == tmp_path / "root" / "here"
    with pytest.raises(PathEscapeError, match=r"symbolic link to .*outside"):
        child(tmp_path / "root", "away", "trajectory")


def test_data_register_refuses_a_name_outside_the_root(tmp_path, capsys):
    for name in ("..", "../evil", "/tmp/x", ""):
        assert main(["data", "register", str(tmp_path), "--name", name, "--spacing", "0.3"]) == 2, name
        err = capsys.readouterr().err
        assert "dataset name" in err and "Traceback" not in err, err
    assert not (tmp_path / "datasets.yaml").exists()


def test_data_split_never_writes_outside_data_splits(tmp_path, capsys):
    root = write_nwm_dataset(tmp_path / "data", n_traj=2, T=12)
    (root / "datasets.yaml").write_text("'..':\n  metric_waypoint_spacing: 0.3\n")  # edited by hand
    assert main(["data", "split", str(root), "--dataset", "..", "--test-fraction", "0.5", "--seed", "0"]) == 2
    assert "dataset name '..'" in capsys.readouterr().err
    assert sorted(p.name for p in (root / "data_splits").iterdir()) == ["recon"]
    assert not (tmp_path / "train").exists() and not (root / "train").exists()


@pytest.mark.parametrize("entry", ["../outside", "/abs/traj"])
def test_a_split_entry_outside_the_dataset_is_refused_by_training_and_named_by_check(tmp_path, capsys, entry):
    root = write_nwm_dataset(tmp_path / "data", n_traj=2, T=20)
    (root / "outside").mkdir()  # exists: `data check` must not say "does not exist"
    split = DatasetPaths(root, "recon").split_file("train")
    split.write_text(split.read_text() + entry + "\n")
    with pytest.raises(DataFormatError, match=rf"{split}:3: split entry"):
        read_split(split)
    args = ["train", "--config", str(SMOKE), "--out", str(tmp_path / "run"), f"data.root={root}",
            "data.datasets=[recon]", "objective.name=parallel", "log.progress=false", "log.tensorboard=false",
            "train.batch_size=4", "train.max_steps=1"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{split}:3" in err and repr(entry) in err and "Traceback" not in err, err
    assert not (tmp_path / "run" / "checkpoints").exists()
    report = check_dataset(root, "recon", decode=False)
    (p,) = [p for p in report.errors if p.kind == "split"]
    assert repr(entry) in p.message and "does not exist" not in p.message and "one directory name" in p.message
    assert main(["data", "check", str(root), "--dataset", "recon", "--no-decode"]) != 0


def test_a_trajectory_linked_from_outside_is_reported_by_check(tmp_path):
    root = write_nwm_dataset(tmp_path / "data", n_traj=2, T=20)
    outside = tmp_path / "elsewhere"
    os.replace(root / "recon" / "traj_1", outside)
    (root / "recon" / "traj_1").symlink_to(outside)
    report = check_dataset(root, "recon", decode=False)
    (p,) = [p for p in report.errors if p.kind == "path"]
    assert p.trajectory == "traj_1" and "outside" in p.message
    with pytest.raises(PathEscapeError):
        DatasetPaths(root, "recon").traj_dir("traj_1")


def test_a_config_dataset_name_outside_the_root_is_refused(tmp_path, capsys):
    args = ["train", "--config", str(SMOKE), "--out", str(tmp_path / "run"), "data.datasets=[../x]"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "data.datasets" in err and "'../x'" in err and not (tmp_path / "run").exists()
