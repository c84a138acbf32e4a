"""The run directory keeps its record: one trainer at a time, resume checks before any write,
checksummed checkpoints, a clear refusal for history without a checkpoint, clean failures."""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from test_trainer import make_toy_run, toy_config  # noqa: E402

from arforcing.training import checkpoint as ckpt  # noqa: E402
from arforcing.training.logging import read_metrics  # noqa: E402
from arforcing.training.run_dir import RunDirError, RunLock, RunLockedError  # noqa: E402
from arforcing.utils.artifacts import CheckpointError  # noqa: E402
from arforcing.utils.digest import sha256_file  # noqa: E402
from arforcing.utils.io import DiskFullError  # noqa: E402


def cfg(steps=2, **kw):
    return toy_config("parallel", steps=steps, log__tensorboard=False, **kw)


def snapshot(run):
    """Bytes of every file of a run directory (to prove nothing was written)."""
    return {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted(Path(run).rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- lock
def test_second_trainer_on_one_run_dir_is_refused_naming_the_holder(tmp_path):
    holder = RunLock(tmp_path)
    assert holder.acquire() is None
    try:
        with pytest.raises(RunLockedError, match=rf"pid {os.getpid()} on host {socket.gethostname()}"):
            make_toy_run(tmp_path, cfg()).fit()
        assert not (tmp_path / "metrics.jsonl").exists() and not (tmp_path / "checkpoints").exists()
    finally:
        holder.release()
    make_toy_run(tmp_path, cfg()).fit()  # released: the run proceeds
    assert not (tmp_path / "train.lock").exists()


def test_lock_held_by_another_process_is_refused(tmp_path):
    code = ("import sys, time; from arforcing.training.run_dir import RunLock; RunLock(sys.argv[1]).acquire(); "
            "print('locked', flush=True); time.sleep(30)")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    child = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, env=env)
    try:
        assert child.stdout.readline().strip() == b"locked"
        with pytest.raises(RunLockedError, match=f"pid {child.pid}"):
            RunLock(tmp_path).acquire()
    finally:
        child.kill()
        child.wait()
    # the kernel dropped the dead holder's lock: its file is stale and is taken over
    lock = RunLock(tmp_path)
    note = lock.acquire()
    assert note is not None and f"pid {child.pid}" in note and "no longer running" in note
    lock.release()


def test_stale_lock_of_a_killed_trainer_is_taken_over(tmp_path, capsys):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "train.lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                                     "started": 0}))
    make_toy_run(tmp_path, cfg()).fit()
    err = capsys.readouterr().err
    assert "took over the stale lock" in err and f"pid {dead.pid}" in err
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2]


# ----------------------------------------------------------------------------- history without checkpoint
def test_history_without_checkpoint_is_refused_and_restart_keeps_the_old_record(tmp_path, capsys):
    make_toy_run(tmp_path, cfg(4)).fit()
    shutil.rmtree(tmp_path / "checkpoints")
    before = snapshot(tmp_path)
    with pytest.raises(RunDirError, match=r"records 4 steps \(last step 4\).*checkpoints is missing.*--restart"):
        make_toy_run(tmp_path, cfg(2)).fit()
    assert snapshot(tmp_path) == before  # metrics.jsonl still has its 4 lines
    make_toy_run(tmp_path, cfg(2), restart=True).fit()
    assert "restart: moved metrics.jsonl" in capsys.readouterr().err
    (old,) = (tmp_path / "previous").iterdir()
    assert [r["step"] for r in read_metrics(old / "metrics.jsonl")] == [1, 2, 3, 4]
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2]


def test_a_run_killed_before_its_first_checkpoint_starts_again_from_step_0(tmp_path, monkeypatch, capsys):
    from arforcing.training.trainer import Trainer

    whole = tmp_path / "whole"
    make_toy_run(whole, cfg(6, checkpoint__every=4)).fit()
    out = tmp_path / "killed"
    real_step = Trainer.train_step

    def killed_at_step_3(self):
        if self.step == 2:
            raise KeyboardInterrupt  # as a kill: steps 1 and 2 are logged, no checkpoint was due (every=4)
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", killed_at_step_3)
    with pytest.raises(KeyboardInterrupt):
        make_toy_run(out, cfg(6, checkpoint__every=4)).fit()
    monkeypatch.undo()
    assert [r["step"] for r in read_metrics(out / "metrics.jsonl")] == [1, 2] and not ckpt.complete_checkpoints(
        out / "checkpoints")
    capsys.readouterr()
    make_toy_run(out, cfg(6, checkpoint__every=4)).fit()
    err = capsys.readouterr().err
    assert "no checkpoint was due yet" in err and "starting again from step 0" in err and "previous" in err
    again, ref = read_metrics(out / "metrics.jsonl"), read_metrics(whole / "metrics.jsonl")
    assert [r["step"] for r in again] == list(range(1, 7))
    assert [r["loss"] for r in again] == [r["loss"] for r in ref]  # the same run as an uninterrupted one
    (old,) = (out / "previous").iterdir()
    assert [r["step"] for r in read_metrics(old / "metrics.jsonl")] == [1, 2]  # the old record is kept


def test_a_run_whose_checkpoint_was_due_is_still_refused(tmp_path):
    make_toy_run(tmp_path, cfg(4, checkpoint__every=2)).fit()
    shutil.rmtree(tmp_path / "checkpoints")  # steps 1-4 recorded, checkpoints at 2 and 4 were due
    with pytest.raises(RunDirError, match=r"records 4 steps.*--restart"):
        make_toy_run(tmp_path, cfg(4, checkpoint__every=2)).fit()


def test_resume_says_from_which_step(tmp_path, capsys):
    make_toy_run(tmp_path, cfg(2)).fit()
    capsys.readouterr()
    make_toy_run(tmp_path, cfg(4)).fit()
    assert f"resuming from step 2 ({tmp_path / 'checkpoints' / 'step_00000002'})" in capsys.readouterr().err


def test_log_is_truncated_only_to_a_checkpoint_that_exists(tmp_path):
    make_toy_run(tmp_path, cfg(4, checkpoint__every=2, checkpoint__keep_every=2)).fit()
    shutil.rmtree(tmp_path / "checkpoints" / "step_00000004")  # latest is gone, step 2 remains
    (tmp_path / "checkpoints" / "latest").unlink()
    make_toy_run(tmp_path, cfg(4, checkpoint__every=2, checkpoint__keep_every=2)).fit()
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2, 3, 4]


# ----------------------------------------------------------------------------- config on resume
def test_changed_config_on_resume_is_refused_before_any_write(tmp_path):
    make_toy_run(tmp_path, cfg(2)).fit()
    before = snapshot(tmp_path)
    changed = cfg(4, optim__lr=2e-3, train__seed=5)
    with pytest.raises(RunDirError, match=r"optim\.lr: 0\.001 -> 0\.002\n  train\.seed: 0 -> 5"):
        make_toy_run(tmp_path, changed).fit()
    assert snapshot(tmp_path) == before  # config.yaml and state.json untouched


def test_allowed_fields_change_freely_on_resume(tmp_path):
    make_toy_run(tmp_path, cfg(2)).fit()
    make_toy_run(tmp_path, cfg(4, checkpoint__every=1, train__num_threads=1, log__progress=False)).fit()
    state = ckpt.read_state(ckpt.resolve_checkpoint(tmp_path))
    assert state["step"] == 4 and state["config_changes"] == []


def test_allowed_config_change_is_recorded_with_its_step(tmp_path, capsys):
    make_toy_run(tmp_path, cfg(2)).fit()
    make_toy_run(tmp_path, cfg(4, optim__lr=2e-3), allow_config_change=True).fit()
    assert "config changed at step 2 (optim.lr)" in capsys.readouterr().err
    state = ckpt.read_state(ckpt.resolve_checkpoint(tmp_path))
    assert state["config_changes"] == [{"step": 2, "changes": {"optim.lr": {"from": 1e-3, "to": 2e-3}}}]
    make_toy_run(tmp_path, cfg(6, optim__lr=2e-3)).fit()  # the new values are now the run's
    assert ckpt.read_state(ckpt.resolve_checkpoint(tmp_path))["config_changes"] == state["config_changes"]


def test_model_change_on_resume_is_refused_even_when_allowed(tmp_path):
    make_toy_run(tmp_path, cfg(2)).fit()
    before = snapshot(tmp_path)
    bigger = cfg(4)
    bigger.model.name = "CDiT-S/2"
    with pytest.raises(RunDirError, match=r"another model \(model\.name\)"):
        make_toy_run(tmp_path, bigger, allow_config_change=True).fit()
    assert snapshot(tmp_path) == before


# ----------------------------------------------------------------------------- checksums and damage
def _latest(run):
    return ckpt.resolve_checkpoint(run)


def test_state_json_records_a_sha256_per_file(tmp_path):
    make_toy_run(tmp_path, cfg(2)).fit()
    latest = _latest(tmp_path)
    files = ckpt.read_state(latest)["files"]
    on_disk = {p.relative_to(latest).as_posix() for p in latest.rglob("*") if p.is_file()} - {"state.json"}
    assert set(files) == on_disk and "rng/rank_0.safetensors" in files
    assert files["model.safetensors"]["sha256"] == sha256_file(latest / "model.safetensors")


def test_flipped_bytes_in_a_checkpoint_are_detected(tmp_path):
    make_toy_run(tmp_path, cfg(2)).fit()
    path = _latest(tmp_path) / "ema.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, valid header: only the digest can tell
    path.write_bytes(bytes(data))
    before = snapshot(tmp_path)
    with pytest.raises(RunDirError, match=r"ema\.safetensors: SHA-256 differs"):
        make_toy_run(tmp_path, cfg(4)).fit()
    assert snapshot(tmp_path) == before


def test_truncated_safetensors_names_the_file(tmp_path):
    make_toy_run(tmp_path, cfg(2)).fit()
    path = _latest(tmp_path) / "model.safetensors"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(RunDirError, match=rf"{path}: 100 bytes, state.json records"):
        make_toy_run(tmp_path, cfg(4)).fit()
    with pytest.raises(CheckpointError, match=rf"{path}: not a readable safetensors file"):
        ckpt.load_tensors(path)  # without a digest to compare, the reader still names the file


def test_truncated_state_json_names_the_file(tmp_path):
    make_toy_run(tmp_path, cfg(2)).fit()
    path = _latest(tmp_path) / "state.json"
    path.write_text(path.read_text()[:50])
    with pytest.raises(CheckpointError, match=rf"{path}: not valid JSON"):
        ckpt.read_checkpoint(path.parent)


def test_previous_valid_resumes_from_the_newest_intact_checkpoint(tmp_path, capsys):
    make_toy_run(tmp_path, cfg(4, checkpoint__every=1, checkpoint__keep_every=1)).fit()
    root = tmp_path / "checkpoints"
    (root / "step_00000004" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(RunDirError, match=r"--resume-from previous-valid.*step_00000003"):
        make_toy_run(tmp_path, cfg(4, checkpoint__every=1, checkpoint__keep_every=1)).fit()
    run = make_toy_run(tmp_path, cfg(4, checkpoint__every=1, checkpoint__keep_every=1),
                       resume_from="previous-valid")
    run.fit()
    err = capsys.readouterr().err
    assert "step_00000004" in err and "renamed it step_00000004.corrupt" in err
    assert f"resuming from {root / 'step_00000003'} (step 3)" in err
    assert run.resumed_from.name == "step_00000003"
    assert (root / "step_00000004.corrupt").is_dir() and _latest(tmp_path).name == "step_00000004"
    assert [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2, 3, 4]


# ----------------------------------------------------------------------------- the run directory itself
def test_out_that_is_a_file_is_named(tmp_path):
    out = tmp_path / "run"
    out.write_text("not a directory")
    with pytest.raises(RunDirError, match=rf"--out {out}: is a file, not a directory"):
        make_toy_run(out, cfg()).fit()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes to read-only directories")
def test_read_only_out_is_a_clear_error(tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o500)
    try:
        with pytest.raises(RunDirError, match="not writable"):
            make_toy_run(out, cfg()).fit()
    finally:
        out.chmod(0o700)


def test_disk_full_during_a_checkpoint_names_it_and_cleans_up(tmp_path, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("safetensors.torch.save_file", full)
    with pytest.raises(DiskFullError, match="disk full while writing"):
        make_toy_run(tmp_path, cfg(2)).fit()
    assert not list((tmp_path / "checkpoints").glob(".tmp-*")) and not list(tmp_path.rglob("*.tmp"))


# ----------------------------------------------------------------------------- the train command
def test_train_command_refuses_then_accepts_with_the_right_flag(tmp_path, capsys):
    from test_trainer import SMOKE, write_nwm_dataset

    from arforcing.cli import main

    root = write_nwm_dataset(tmp_path / "data", n_traj=2, T=20)
    out = tmp_path / "run"
    args = ["train", "--config", str(SMOKE), "--out", str(out), f"data.root={root}", "data.datasets=[recon]",
            "objective.name=parallel", "checkpoint.every=2", "log.progress=false", "log.tensorboard=false",
            "train.batch_size=4", "train.max_steps=2"]
    assert main(args) == 0
    assert main(args + ["optim.lr=2e-3"]) == 2
    err = capsys.readouterr().err
    assert "optim.lr: 0.001 -> 0.002" in err and "--allow-config-change" in err and "Traceback" not in err
    assert main(args + ["optim.lr=2e-3", "train.max_steps=3", "--allow-config-change"]) == 0
    shutil.rmtree(out / "checkpoints")
    assert main(args + ["optim.lr=2e-3"]) == 2
    assert "records 3 steps" in capsys.readouterr().err
    assert main(args + ["optim.lr=2e-3", "--restart"]) == 0
    assert [r["step"] for r in read_metrics(out / "metrics.jsonl")] == [1, 2]


def test_a_field_added_since_the_checkpoint_counts_as_its_default():
    from arforcing.config import Config, config_to_dict
    from arforcing.training.run_dir import config_diff

    old = config_to_dict(Config())
    del old["train"]["num_threads"], old["optim"]["eps"]  # as written by a version without these fields
    new = config_to_dict(Config())
    assert config_diff(old, new) == {}
    new["optim"]["eps"] = 1e-6
    assert config_diff(old, new) == {"optim.eps": (None, 1e-6)}


def test_out_that_cannot_be_created_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RunDirError, match=rf"--out {blocker / 'run'}: cannot create the run directory"):
        make_toy_run(blocker / "run", cfg()).fit()
