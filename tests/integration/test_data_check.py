"""`data check` / `data split` / `data register` on tiny datasets written on the fly."""

import pickle

import numpy as np
import pytest

from arforcing.cli import main
from arforcing.data.check import check_dataset
from arforcing.data.format import DatasetPaths, read_split, write_eval_index, write_split, write_trajectory
from arforcing.data.split import make_splits, split_dataset

SPACING = 0.25  # recon


def _write(root, name, t, dataset="recon", step=SPACING, seed=0):
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.1, t))
    pos = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * step, axis=0)
    frames = rng.integers(0, 256, size=(t, 12, 16, 3), dtype=np.uint8)
    return write_trajectory(root / dataset / name, frames, pos, yaw, quality=80)


@pytest.fixture
def clean(tmp_path):
    for i in range(4):
        _write(tmp_path, f"traj_{i}", 10 + i, seed=i)
    p = DatasetPaths(tmp_path, "recon")
    write_split(p.split_file("train"), ["traj_0", "traj_1", "traj_2"])
    write_split(p.split_file("test"), ["traj_3"])
    write_eval_index(p.eval_index("test", "time"), [("traj_3", 3, -3, 9), ("traj_3", 5, 1, 4)])
    return tmp_path


def test_clean_dataset(clean, capsys):
    report = check_dataset(clean, "recon", image_size=12)  # the 16x12 test frames are no smaller than that
    assert report.ok and not report.problems
    assert report.trajectories == report.good_trajectories == 4 and report.frames == 10 + 11 + 12 + 13
    # a sample needs 4 context + 1 future frame: T - 4 samples per trajectory
    assert report.splits["train"].usable_samples == 6 + 7 + 8
    assert report.splits["test"].usable_samples == 9 and report.splits["test"].frames == 13
    assert report.eval_indices["time"] == (2, 0)
    assert report.median_step == pytest.approx(SPACING)
    assert main(["data", "check", str(clean), "--dataset", "recon"]) == 0
    out = capsys.readouterr().out
    assert "split train: 3 listed, 3 usable, 33 frames, 21 usable samples" in out
    assert "median/spacing = 1.00" in out and out.strip().endswith("OK")
    assert check_dataset(clean, "recon", horizon=8).splits["test"].usable_samples == 2


def _break_everything(root):
    """One dataset with every bad-input case of the issue at once."""
    d = root / "recon"
    (d / "traj_0" / "4.jpg").unlink()  # missing frame
    data = (d / "traj_1" / "2.jpg").read_bytes()
    (d / "traj_1" / "2.jpg").write_bytes(data[: len(data) // 2])  # truncated JPEG
    (d / "traj_1" / "5.jpg").write_bytes(b"garbage")  # corrupt JPEG
    (d / "traj_2" / "traj_data.pkl").unlink()  # pkl missing
    _write(root, "no_yaw", 8)
    (d / "no_yaw" / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((8, 2))}))
    _write(root, "no_pos", 8)
    (d / "no_pos" / "traj_data.pkl").write_bytes(pickle.dumps({"yaw": np.zeros(8)}))
    _write(root, "nan", 8)
    pos = np.zeros((8, 2))
    pos[6, 1] = np.nan
    (d / "nan" / "traj_data.pkl").write_bytes(pickle.dumps({"position": pos, "yaw": np.zeros(8)}))
    _write(root, "inf", 8)
    (d / "inf" / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((8, 2)), "yaw": np.full(8, np.inf)}))
    _write(root, "mismatch", 8)  # 8 frames, 9 poses
    (d / "mismatch" / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((9, 2)), "yaw": np.zeros(9)}))
    _write(root, "extra", 8)  # 8 poses, 9 frames
    (d / "extra" / "8.jpg").write_bytes((d / "extra" / "0.jpg").read_bytes())
    _write(root, "short", 4)  # 4 frames: no room for 4 context + 1 future
    p = DatasetPaths(root, "recon")
    write_split(p.split_file("train"), ["traj_0", "traj_1", "traj_2", "ghost"])  # split names a missing trajectory
    write_eval_index(
        p.eval_index("test", "rollout"),
        [("traj_3", 3, -3, 9), ("traj_3", 5, 1, 64), ("traj_3", 13, 0, 0), ("ghost", 3, 0, 1), ("traj_3", 1, 0, 1)],
    )


EXPECTED = [
    ("missing_frame", "traj_0/4.jpg"),
    ("corrupt_jpeg", "traj_1/2.jpg"),
    ("corrupt_jpeg", "traj_1/5.jpg"),
    ("traj_data", "traj_2/traj_data.pkl"),
    ("traj_data", "no_yaw/traj_data.pkl"),
    ("traj_data", "no_pos/traj_data.pkl"),
    ("traj_data", "nan/traj_data.pkl"),
    ("traj_data", "inf/traj_data.pkl"),
    ("missing_frame", "mismatch/8.jpg"),
    ("length_mismatch", "extra"),
    ("split", "train/traj_names.txt"),
    ("eval_index", "entry 1"),
    ("eval_index", "entry 2"),
    ("eval_index", "entry 3"),
    ("eval_index", "entry 4"),
]


def test_reports_every_problem_in_one_run(clean):
    _break_everything(clean)
    report = check_dataset(clean, "recon", workers=2)
    assert not report.ok
    errors = [(p.kind, p.where) for p in report.errors]
    for kind, where in EXPECTED:
        assert any(k == kind and where in w for k, w in errors), (kind, where, errors)
    assert len(errors) == len(EXPECTED)
    msgs = {p.where.split("/recon/")[-1]: p.message for p in report.errors}
    assert "missing field(s) 'yaw'" in msgs["no_yaw/traj_data.pkl"]
    assert "missing field(s) 'position'" in msgs["no_pos/traj_data.pkl"]
    assert "NaN/inf at index 6" in msgs["nan/traj_data.pkl"]
    assert "missing traj_data.pkl" in msgs["traj_2/traj_data.pkl"]
    assert "9 frames but traj_data.pkl has 8 poses" in msgs["extra"]
    short = [p for p in report.problems if p.kind == "too_short"]
    assert [p.severity for p in short] == ["warning"] and "at least 5" in short[0].message
    entry = {p.where.split(" entry ")[-1][:1]: p.message for p in report.errors if p.kind == "eval_index"}
    assert "past the trajectory's end" in entry["1"] and "frames 0..12" in entry["1"]
    assert "past the trajectory's end" in entry["2"]
    assert "'ghost' does not exist" in entry["3"]
    assert "no room for 4 context frames" in entry["4"]
    assert report.splits["train"].usable_trajectories == 0  # traj_0..2 all broken
    assert report.good_trajectories == 2  # only traj_3 and the (valid but sample-less) short one survive
    assert report.eval_indices["rollout"] == (5, 4)


def test_cli_reports_all_and_fails(clean, capsys):
    _break_everything(clean)
    assert main(["data", "check", str(clean), "--dataset", "recon"]) == 1
    out = capsys.readouterr().out
    for kind, where in EXPECTED:
        assert any(kind in line and where in line for line in out.splitlines()), (kind, where)
    assert f"problems: {len(EXPECTED)} error(s)" in out and out.strip().endswith("FAILED")


def test_skip_bad_counts_skipped(clean, capsys):
    _break_everything(clean)
    report = check_dataset(clean, "recon", skip_bad=True)
    assert report.ok and len([p for p in report.problems if p.skipped]) == len(EXPECTED)
    assert main(["data", "check", str(clean), "--dataset", "recon", "--skip-bad"]) == 0
    out = capsys.readouterr().out
    assert "skipped (--skip-bad): 9 trajectories, 1 split entries, 4 eval index entries" in out  # "short" is only warned about


def test_unknown_dataset_still_checks_files(clean, capsys):
    (clean / "recon").rename(clean / "mystery")
    assert main(["data", "check", str(clean), "--dataset", "mystery"]) == 1
    out = capsys.readouterr().out
    assert "unknown dataset 'mystery'" in out and "recon" in out and "go_stanford" in out
    assert "trajectories: 4 found, 4 valid" in out
    assert "registered metric_waypoint_spacing unknown" in out


def test_spacing_warning(tmp_path):
    for i in range(2):
        _write(tmp_path, f"t{i}", 8, step=1.0)  # 4x the registered 0.25 m
    report = check_dataset(tmp_path, "recon", decode=False)
    assert report.ok  # a warning, not an error
    assert any(p.kind == "spacing" and "4.00x" in p.message for p in report.problems)


def test_nwm_checkout_layout_with_alias(tmp_path, capsys):
    # NWM's layout: frames under data/tartan, splits in the NWM repo's data_splits/tartan_drive/
    for i in range(3):
        _write(tmp_path / "data", f"t{i}", 8, dataset="tartan", step=0.72)
    nwm = DatasetPaths(tmp_path / "data", "tartan_drive", splits=tmp_path / "nwm" / "data_splits")
    assert nwm.data_dir == tmp_path / "data" / "tartan"  # found under the alias
    assert nwm.split_file("train") == tmp_path / "nwm" / "data_splits" / "tartan_drive" / "train" / "traj_names.txt"
    write_split(nwm.split_file("train"), ["t0", "t1"])
    write_split(nwm.split_file("test"), ["t2"])
    args = ["data", "check", str(tmp_path / "data"), "--dataset", "tartan_drive", "--splits", str(tmp_path / "nwm" / "data_splits")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "split train: 2 listed, 2 usable" in out and "data_splits/tartan_drive" in out and "data/tartan," in out


def test_resolution_report_and_short_warnings(tmp_path, capsys):
    for i in range(2):
        _write(tmp_path, f"t{i}", 8, seed=i)  # 16x12 frames
    _write(tmp_path, "tiny", 3)
    report = check_dataset(tmp_path, "recon", decode=False)
    assert report.ok and report.resolutions == {(16, 12): 3}
    warnings = {p.kind: p for p in report.problems if p.severity == "warning"}
    assert "eval` refuses them" in warnings["resolution"].message
    assert "tiny" in warnings["too_short"].where and "gives no sample" in warnings["too_short"].message
    assert main(["data", "check", str(tmp_path), "--dataset", "recon", "--image-size", "12"]) == 0
    out = capsys.readouterr().out
    assert "frame resolution: 16x12 (3 traj); the tokenizer's input is 12x12" in out and "resolution:" not in out.split("problems:")[1]
    wide = tmp_path / "wide"
    rng = np.random.default_rng(0)
    write_trajectory(wide / "recon" / "w", rng.integers(0, 256, (6, 200, 320, 3), dtype=np.uint8),
                     np.cumsum(np.full((6, 2), 0.2), 0), np.zeros(6))
    msg = [p.message for p in check_dataset(wide, "recon", decode=False).problems if p.kind == "resolution"]
    assert msg == ["1 trajectories have 320x200 frames whose 4:3 crop is 200 px high, below the tokenizer's 224: "
                   "training and latent encoding upsample them"]


def test_missing_dataset_dir(tmp_path, capsys):
    assert main(["data", "check", str(tmp_path), "--dataset", "recon"]) == 1
    assert "dataset directory does not exist" in capsys.readouterr().out


def test_make_splits_reproducible():
    names = [f"t{i}" for i in range(20)]
    a = make_splits(names, 0.25, seed=3)
    assert a == make_splits(list(reversed(names)), 0.25, seed=3)  # independent of listing order
    assert len(a[1]) == 5 and sorted(a[0] + a[1]) == sorted(names) and not set(a[0]) & set(a[1])
    assert make_splits(names, 0.25, seed=4) != a
    assert len(make_splits(["a", "b"], 0.01, 0)[1]) == 1  # both splits non-empty
    with pytest.raises(ValueError, match="test fraction"):
        make_splits(names, 1.5, 0)


def test_split_command(tmp_path, capsys):
    for i in range(6):
        _write(tmp_path, f"t{i}", 6, seed=i)
    argv = ["data", "split", str(tmp_path), "--dataset", "recon", "--test-fraction", "0.34", "--seed", "7"]
    assert main(argv) == 0
    p = DatasetPaths(tmp_path, "recon")
    train, test = read_split(p.split_file("train")), read_split(p.split_file("test"))
    assert len(test) == 2 and len(train) == 4 and sorted(train + test) == [f"t{i}" for i in range(6)]
    assert (train, test) == make_splits([f"t{i}" for i in range(6)], 0.34, 7)
    assert main(argv) == 2  # refuses to overwrite
    assert "already exist" in capsys.readouterr().err
    assert main(argv + ["--force"]) == 0
    assert read_split(p.split_file("test")) == test  # same seed, same split
    assert main(["data", "check", str(tmp_path), "--dataset", "recon"]) == 0


def test_split_bad_trajectories(tmp_path, capsys):
    for i in range(4):
        _write(tmp_path, f"t{i}", 6, seed=i)
    (tmp_path / "recon" / "t2" / "traj_data.pkl").unlink()
    argv = ["data", "split", str(tmp_path), "--dataset", "recon", "--test-fraction", "0.5", "--seed", "0"]
    assert main(argv) == 2
    assert "1 invalid trajectories" in capsys.readouterr().err
    train, test, _ = split_dataset(tmp_path, "recon", 0.5, 0, skip_bad=True, log=lambda m: print(m))
    assert "skipped 1 invalid trajectories" in capsys.readouterr().out
    assert sorted(train + test) == ["t0", "t1", "t3"]
    assert main(argv[:4] + ["nope"] + argv[5:]) == 2
    assert "unknown dataset 'nope'" in capsys.readouterr().err


def test_register_and_list(tmp_path, capsys):
    assert main(["data", "register", str(tmp_path), "--name", "world", "--spacing", "0.5", "--description", "synthetic"]) == 0
    for i in range(2):
        _write(tmp_path, f"t{i}", 6, dataset="world", step=0.5)
    assert main(["data", "check", str(tmp_path), "--dataset", "world", "--no-decode"]) == 0
    capsys.readouterr()
    assert main(["data", "list", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "world: spacing 0.5 m" in out and "recon: spacing 0.25 m" in out
    assert main(["data", "register", str(tmp_path), "--name", "world", "--spacing", "0.6"]) == 2
    assert main(["data", "register", str(tmp_path), "--name", "bad", "--spacing", "-1"]) == 2
    assert "metric_waypoint_spacing" in capsys.readouterr().err
    assert main(["data"]) == 2  # no subcommand: help
    assert "check" in capsys.readouterr().out


def test_load_split_trajectories(clean, capsys):
    from arforcing.data.format import DataFormatError
    from arforcing.data.split import load_split_trajectories

    p = DatasetPaths(clean, "recon")
    assert [t.name for t in load_split_trajectories(p, "train")] == ["traj_0", "traj_1", "traj_2"]
    (clean / "recon" / "traj_1" / "3.jpg").unlink()
    with pytest.raises(DataFormatError, match="(?s)1 unusable trajectories.*traj_1.*3.jpg"):
        load_split_trajectories(p, "train")
    with pytest.raises(DataFormatError, match="(?s)traj_0.*fewer than the 11"):
        load_split_trajectories(p, "train", min_length=11, skip_bad=False)
    got = load_split_trajectories(p, "train", min_length=11, skip_bad=True)
    assert [t.name for t in got] == ["traj_2"]
    assert "split train: skipped 2 of 3 trajectories" in capsys.readouterr().err


def test_an_embedded_world_gets_no_sd_vae_resolution_warning_unless_asked(smoke_world):
    from arforcing.data.check import check_dataset

    report = check_dataset(smoke_world, "world_office", decode=False)
    assert not [p for p in report.problems if p.kind == "resolution"]
    assert "rendered for its own tokenizer" in report.format()
    asked = check_dataset(smoke_world, "world_office", decode=False, image_size=224)
    assert [p for p in asked.problems if p.kind == "resolution"]
