"""The exit-code contract (0 ok, 1 run-time failure, 2 usage or input error; tracebacks only for bugs
or with --debug) and clear messages for bad configs, non-checkpoint files and broken report input."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from arforcing.cli import EXIT_FAILURE, EXIT_USAGE, exit_code, main
from arforcing.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[2]


def run_cli(*args):
    proc = subprocess.run([sys.executable, "-m", "arforcing", *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    return proc.returncode, proc.stderr


# ----------------------------------------------------------------------------- the contract
def test_exit_codes_by_error_kind():
    from arforcing.utils.artifacts import CheckpointError
    from arforcing.training.run_dir import RunDirError
    from arforcing.utils.io import DiskFullError

    for err in (ValueError("x"), ConfigError("x"), FileNotFoundError("x"), CheckpointError("x"),
                RunDirError("x"), PermissionError("x")):
        assert exit_code(err) == EXIT_USAGE, err
    for err in (DiskFullError(errno.ENOSPC, "x"), OSError(errno.EIO, "x"), MemoryError()):
        assert exit_code(err) == EXIT_FAILURE, err
    assert exit_code(torch.OutOfMemoryError("CUDA out of memory")) == EXIT_FAILURE
    for bug in (KeyError("x"), TypeError("x"), AttributeError("x")):
        assert exit_code(bug) is None  # bugs keep their traceback


def test_input_error_exits_2_with_a_message_and_no_traceback(tmp_path):
    code, err = run_cli("train", "--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "run"))
    assert code == 2 and "config file not found" in err and "Traceback" not in err


def test_debug_shows_the_traceback_of_an_input_error(tmp_path):
    code, err = run_cli("--debug", "train", "--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "r"))
    assert code == 2 and "Traceback" in err and "config file not found" in err


def test_usage_error_exits_2():
    code, err = run_cli("train", "--no-such-flag")
    assert code == 2 and "usage:" in err


def test_run_time_failure_exits_1_with_a_message(monkeypatch, capsys):
    import arforcing.commands.world as world_cmd

    def full(args):
        from arforcing.utils.io import DiskFullError

        raise DiskFullError(errno.ENOSPC, "disk full while writing /data/x.jpg (nothing was replaced)")

    monkeypatch.setattr(world_cmd, "_generate", full)
    assert main(["world", "generate", "--out", "/nonexistent/w"]) == 1
    err = capsys.readouterr().err
    assert "disk full while writing /data/x.jpg" in err and "Traceback" not in err


def test_a_bug_keeps_its_traceback(monkeypatch):
    import arforcing.commands.world as world_cmd

    monkeypatch.setattr(world_cmd, "_generate", lambda args: {}["missing"])
    with pytest.raises(KeyError):
        main(["world", "generate", "--out", "/nonexistent/w"])


# ----------------------------------------------------------------------------- configs
def test_yaml_syntax_error_names_file_and_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("train:\n  max_steps: 10\n  seed: [1, 2\nmodel:\n  name: x\n")
    with pytest.raises(ConfigError, match=rf"{path}:\d+:\d+: not valid YAML") as err:
        load_config(path)
    line = int(str(err.value).split(f"{path}:")[1].split(":")[0])
    assert 3 <= line <= 4  # the unclosed list of line 3 (PyYAML reports where it noticed)


def test_empty_config_is_refused(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("# nothing yet\n")
    with pytest.raises(ConfigError, match="the config is empty"):
        load_config(path)


@pytest.mark.parametrize("value", ["-1e-4", ".nan", "0", ".inf"])
def test_bad_learning_rate_names_optim_lr(tmp_path, value):
    path = tmp_path / "c.yaml"
    path.write_text(f"train:\n  max_steps: 1\noptim:\n  lr: {value}\n")
    with pytest.raises(ConfigError, match=r"optim\.lr = .*: expected a finite number > 0"):
        load_config(path)


# ----------------------------------------------------------------------------- untrusted files
def test_model_info_on_a_non_checkpoint_says_so(tmp_path, capsys):
    path = tmp_path / "notes.pth"
    path.write_text("these are my notes, not weights\n")
    for args in (["model", "info", str(path)], ["model", "info", str(path), "--trust-pickle"],
                 ["model", "import-nwm", str(path), "--out", str(tmp_path / "m")]):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "not a PyTorch checkpoint" in err and "--trust-pickle" not in err, args


def test_truncated_torch_zip_is_named(tmp_path, capsys):
    path = tmp_path / "ckpt.pth.tar"
    torch.save({"ema": {"w": torch.zeros(64, 64)}}, path)
    path.write_bytes(path.read_bytes()[:2000])
    assert main(["model", "info", str(path), "--trust-pickle"]) == 2
    assert "damaged or truncated zip archive" in capsys.readouterr().err


def test_garbage_pickle_with_trust_pickle_is_a_message_not_a_traceback(tmp_path, capsys):
    path = tmp_path / "ckpt.pth"
    path.write_bytes(b"\x80\x04garbage that is no pickle at all")
    assert main(["model", "info", str(path), "--trust-pickle"]) == 2
    assert "not a readable PyTorch checkpoint" in capsys.readouterr().err


def test_garbled_safetensors_in_a_model_dir_names_the_file(tmp_path, capsys):
    from arforcing.models import CDiT_models
    from arforcing.models.checkpoint import save_model

    model = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, in_channels=4)
    save_model(tmp_path / "m", model)
    (tmp_path / "m" / "model.safetensors").write_bytes(b"\xff" * 64)
    assert main(["model", "info", str(tmp_path / "m")]) == 1  # config.json's digest record tells first
    assert f"{tmp_path / 'm' / 'model.safetensors'}: 64 bytes, config.json records" in capsys.readouterr().err
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    del config["files"]  # a directory written before digests were recorded
    (tmp_path / "m" / "config.json").write_text(json.dumps(config))
    assert main(["model", "info", str(tmp_path / "m")]) == 2
    assert f"{tmp_path / 'm' / 'model.safetensors'}: not a readable safetensors file" in capsys.readouterr().err


def test_report_on_a_json_missing_fields_names_them(tmp_path, capsys):
    path = tmp_path / "visual_x.json"
    path.write_text(json.dumps({"schema": "arforcing.eval.visual/1", "dataset": "recon", "mode_name": "time"}))
    assert main(["report", str(path), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err
    assert f"{path}: has the schema" in err and "models" in err and "Traceback" not in err
