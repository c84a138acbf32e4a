"""Data never silently wrong: yaw units, mixed frame sizes, split files from other tools, stale eval
indices, and latent caches whose frames or poses changed after they were built."""

from __future__ import annotations

import os
import unicodedata

import numpy as np
import pytest

from arforcing.cli import main
from arforcing.data.check import check_dataset
from arforcing.data.format import DatasetPaths, read_split, write_eval_index, write_split, write_trajectory
from arforcing.data.latent_cache import LatentCache, StaleCacheError, build_latent_cache
from arforcing.data.split import split_dataset
from arforcing.tokenizers import PixelTokenizer

SPACING = 0.25  # recon


def write(root, name, t=12, *, degrees=False, wrap=False, sizes=None, seed=0, dataset="recon"):
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.15, t)) + 3.0
    pos = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * SPACING, axis=0)
    if wrap:
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi  # radians wrapped to [-pi, pi): jumps of ~2 pi
    if degrees:
        yaw = np.degrees(yaw)
    sizes = sizes or [(12, 16)] * t
    frames = [rng.integers(0, 256, size=(*hw, 3), dtype=np.uint8) for hw in sizes]
    return write_trajectory(root / dataset / name, frames, pos, yaw, quality=80)


def kinds(report, severity="error"):
    return {p.kind for p in report.problems if p.severity == severity}


# ----------------------------------------------------------------------------- data check
def test_yaw_in_degrees_fails_the_check(tmp_path, capsys):
    for i in range(3):
        write(tmp_path, f"t{i}", degrees=True, seed=i)
    report = check_dataset(tmp_path, "recon")
    assert not report.ok and "yaw_units" in kinds(report)
    assert main(["data", "check", str(tmp_path), "--dataset", "recon"]) != 0
    out = capsys.readouterr().out
    assert "yaw must be in radians: is it in degrees?" in out and "FAILED" in out


def test_yaw_in_radians_passes_wrapped_or_not(tmp_path):
    for i in range(3):
        write(tmp_path / "plain", f"t{i}", seed=i)
        write(tmp_path / "wrapped", f"t{i}", wrap=True, seed=i, t=40)
    for root in (tmp_path / "plain", tmp_path / "wrapped"):
        report = check_dataset(root, "recon")
        assert "yaw_units" not in kinds(report) | kinds(report, "warning"), report.format()
        assert report.median_turn < 0.5


def test_mixed_frame_sizes_in_one_trajectory_warn(tmp_path):
    write(tmp_path, "mixed", t=6, sizes=[(12, 16)] * 5 + [(24, 32)])
    report = check_dataset(tmp_path, "recon", horizon=1)
    (p,) = [p for p in report.problems if p.kind == "frame_size"]
    assert p.severity == "warning" and "16x12 (e.g. 0.jpg), 32x24 (e.g. 5.jpg)" in p.message


def test_split_file_with_a_bom_is_accepted(tmp_path):
    path = tmp_path / "traj_names.txt"
    path.write_bytes("\ufefft0\nt1\n".encode("utf-8"))
    assert read_split(path) == ["t0", "t1"]


def test_nfd_and_nfc_names_are_explained(tmp_path):
    nfc = unicodedata.normalize("NFC", "café")
    write(tmp_path, nfc)
    nfd = unicodedata.normalize("NFD", nfc)
    if (tmp_path / "recon" / nfd).is_dir():
        pytest.skip("this file system normalises names itself")
    write_split(DatasetPaths(tmp_path, "recon").split_file("train"), [nfd])
    report = check_dataset(tmp_path, "recon")
    (p,) = [p for p in report.problems if p.kind == "split" and "names trajectory" in p.message]
    assert "another Unicode normal form (NFD in the split file, NFC on disk)" in p.message


def test_resplit_moves_old_eval_indices_aside(tmp_path):
    for i in range(6):
        write(tmp_path, f"t{i}", seed=i)
    split_dataset(tmp_path, "recon", 0.34, seed=0)
    paths = DatasetPaths(tmp_path, "recon")
    old_test = read_split(paths.split_file("test"))
    write_eval_index(paths.eval_index("test", "time"), [(old_test[0], 3, -3, 8)])
    split_dataset(tmp_path, "recon", 0.5, seed=0, overwrite=True)  # 3 test trajectories instead of 2
    assert len(read_split(paths.split_file("test"))) == 3
    assert not paths.eval_index("test", "time").exists()
    assert paths.eval_index("test", "time").with_name("time.pkl.old-split").is_file()


def test_check_warns_about_an_eval_index_of_another_split(tmp_path):
    for i in range(4):
        write(tmp_path, f"t{i}", seed=i)
    paths = DatasetPaths(tmp_path, "recon")
    write_split(paths.split_file("train"), ["t0", "t1", "t2"])
    write_split(paths.split_file("test"), ["t3"])
    write_eval_index(paths.eval_index("test", "time"), [("t0", 3, -3, 8)])
    report = check_dataset(tmp_path, "recon")
    assert any(p.kind == "eval_index" and "not in the test split" in p.message for p in report.problems)


def test_register_conflict_names_the_cli_flag(tmp_path):
    from arforcing.data.registry import DatasetSpec, register_dataset

    register_dataset(DatasetSpec("bot", 0.2), root=tmp_path)
    with pytest.raises(ValueError, match="--force"):
        register_dataset(DatasetSpec("bot", 0.3), root=tmp_path)


# ----------------------------------------------------------------------------- latent cache
@pytest.fixture
def cached(tmp_path):
    root = tmp_path / "root"
    for i in range(2):
        write(root, f"t{i}", t=8, seed=i)
    paths = DatasetPaths(root, "recon")
    tok = PixelTokenizer(resolution=4)
    build_latent_cache(paths, tok, 16, tmp_path / "cache", batch_size=4, log=lambda m: None)
    return paths, tok, tmp_path / "cache"


def test_cache_is_refused_on_open_after_poses_changed(cached):
    paths, tok, cache = cached
    LatentCache.open(cache, tokenizer=tok, image_size=16)  # unchanged: opens
    t = write(paths.root, "t1", t=8, seed=99, dataset="recon_new")  # other poses, same frame count
    os.replace(paths.traj_dir("t1") / "traj_data.pkl", paths.traj_dir("t1") / "old.pkl")
    os.replace(t.dir / "traj_data.pkl", paths.traj_dir("t1") / "traj_data.pkl")
    with pytest.raises(StaleCacheError, match=r"1 trajectories changed \(t1\)"):
        LatentCache.open(cache, tokenizer=tok, image_size=16)


def test_cache_is_refused_after_every_jpeg_was_replaced(cached, capsys):
    paths, tok, cache = cached
    frames = sorted(paths.traj_dir("t0").glob("*.jpg"))
    from PIL import Image

    rng = np.random.default_rng(7)
    for f in frames:  # new content, same names, same count, same poses
        Image.fromarray(rng.integers(0, 256, size=(12, 16, 3), dtype=np.uint8)).save(f, quality=80)
        st = f.stat()  # a same-size rewrite within the clock's resolution still moves mtime forward
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    with pytest.raises(StaleCacheError, match=r"t0.*frame files \(size or modification time\)"):
        LatentCache.open(cache, tokenizer=tok, image_size=16)
    # and `tokenizer encode` no longer says "nothing to do"
    with pytest.raises(StaleCacheError, match="trajectories changed"):
        build_latent_cache(paths, tok, 16, cache, batch_size=4, log=print)
    assert "nothing to do" not in capsys.readouterr().out


def test_cache_without_its_data_folder_opens_with_a_note(cached):
    paths, tok, cache = cached
    notes = []
    os.replace(paths.data_dir, paths.root / "moved")
    LatentCache.open(cache, tokenizer=tok, image_size=16, log=notes.append)
    assert notes and "cannot be checked" in notes[0]


# ----------------------------------------------------------------------------- the second sweep
def test_an_empty_dataset_fails_the_check(tmp_path, capsys):
    (tmp_path / "recon").mkdir()
    report = check_dataset(tmp_path, "recon")
    assert not report.ok and "dataset" in kinds(report)
    assert main(["data", "check", str(tmp_path), "--dataset", "recon"]) == 1
    out = capsys.readouterr().out
    assert "holds no trajectories" in out and "FAILED" in out


def test_one_trajectory_with_yaw_in_degrees_is_named(tmp_path):
    for i in range(4):
        write(tmp_path, f"t{i}", seed=i, degrees=i == 2)
    report = check_dataset(tmp_path, "recon")
    (p,) = [p for p in report.errors if p.kind == "yaw_units"]
    assert p.trajectory == "t2" and "t2" in p.where and "is it in degrees?" in p.message
    assert report.good_trajectories == 3


def test_a_truncated_latents_file_is_named(cached):
    paths, tok, cache = cached
    latents = cache / "latents.npy"
    latents.write_bytes(latents.read_bytes()[:200])
    with pytest.raises(ValueError, match=rf"{latents}: .*truncated or garbled.*tokenizer encode"):
        LatentCache.open(cache, tokenizer=tok, image_size=16)


def test_a_garbled_cache_meta_json_is_named(cached):
    paths, tok, cache = cached
    meta = cache / "meta.json"
    meta.write_text(meta.read_text()[:40])
    with pytest.raises(ValueError, match=rf"{meta}: not valid JSON.*tokenizer encode"):
        LatentCache.open(cache, tokenizer=tok, image_size=16)
    with pytest.raises(ValueError, match=rf"{meta}: not valid JSON"):
        build_latent_cache(paths, tok, 16, cache, batch_size=4, log=lambda m: None)


def test_a_corrupt_jpeg_read_by_a_worker_is_named_without_a_traceback(tmp_path, capsys):
    from test_trainer import SMOKE, write_nwm_dataset

    root = write_nwm_dataset(tmp_path / "data", n_traj=2, T=20)
    bad = root / "recon" / "traj_0" / "5.jpg"
    bad.write_bytes(b"\xff\xd8\xff garbage, no JPEG")
    args = ["train", "--config", str(SMOKE), "--out", str(tmp_path / "run"), f"data.root={root}",
            "data.datasets=[recon]", "objective.name=parallel", "log.progress=false", "log.tensorboard=false",
            "train.batch_size=16", "train.max_steps=3", "data.num_workers=2", "data.cache_frames=0"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "corrupt or truncated image" in err, err
    assert "Traceback" not in err and "Original" not in err, err
