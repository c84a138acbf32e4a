"""Messages name the file, field or value and the way out; no wrong answer exits 0; an untrusted
policy file never runs code and is reported without torch's advice to unpickle it fully."""

from __future__ import annotations

import os

import pytest
import torch

from test_reliability_weights import tiny, train_args  # noqa: F401  (the module-scoped tiny run)

from arforcing.cli import main


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.mark.parametrize("kind", ["gnm", "nomad"])
def test_policy_import_of_a_zip_referencing_os_system_runs_nothing(tmp_path, capsys, kind):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pth"
    torch.save({"model": _Evil(marker)}, path)
    assert main(["policy", "import", str(path), "--kind", kind, "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "system" in err and "Traceback" not in err, err
    assert "weights_only=False" not in err and "weights_only` set to `False" not in err, err
    assert not marker.exists() and not (tmp_path / "p").exists()


@pytest.mark.parametrize("kind", ["gnm", "nomad"])
def test_policy_import_of_random_bytes_says_what_the_file_is(tmp_path, capsys, kind):
    path = tmp_path / "random.pth"
    path.write_bytes(os.urandom(4096).replace(b"PK", b"pk").replace(b"\x80", b"\x81"))
    assert main(["policy", "import", str(path), "--kind", kind, "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "not a" in err and "Traceback" not in err and "weights_only" not in err, err


def test_a_missing_local_checkpoint_is_a_local_error(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").mkdir()
    assert main(["eval", "visual", "--checkpoint", "runs/nonexistent", "--data", str(tmp_path), "--dataset", "recon",
                 "--out", str(tmp_path / "eval")]) == 2
    err = capsys.readouterr().err
    assert "runs/nonexistent" in err and "no such run or model directory" in err, err
    assert "hub" not in err.lower() and "Traceback" not in err, err


def test_a_policy_run_passed_as_a_world_model_says_use_policy(tmp_path, capsys, tiny):  # noqa: F811
    from arforcing.policies import build_policy, get_policy_config
    from arforcing.policies.checkpoint import save_policy

    root, _ = tiny
    config = get_policy_config("gnm-cpu")
    save_policy(tmp_path / "p", build_policy(config), config)
    assert main(["eval", "visual", "--checkpoint", str(tmp_path / "p"), "--data", str(root), "--dataset", "recon",
                 "--out", str(tmp_path / "eval")]) == 2
    err = capsys.readouterr().err
    assert "this is a policy" in err and "--policy" in err and "unknown section" not in err, err


def test_a_planning_horizon_longer_than_every_trajectory_is_an_error(tmp_path, capsys, tiny):  # noqa: F811
    root, run = tiny
    code = main(["eval", "plan", "--checkpoint", str(run), "--data", str(root), "--dataset", "recon",
                 "--split", "train", "--index", "generate", "--cost", "latent", "--candidates", "8", "--repeats", "1",
                 "--horizons", "40", "--out", str(tmp_path / "plan"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--horizons 40" in err and "160 frames" in err and "choose a horizon" in err, err
    assert not list((tmp_path / "plan").glob("*.json")) if (tmp_path / "plan").exists() else True


def test_overrides_may_come_before_the_options(tmp_path, capsys):
    from test_trainer import SMOKE

    from arforcing.cli import build_parser

    out = tmp_path / "run"
    assert main(["train", "--config", str(SMOKE), "log.progress=false", "--out", str(out), "train.seeed=1"]) == 2
    assert "unknown field train.seeed" in capsys.readouterr().err  # the override was read, not refused by argparse
    args, extra = build_parser().parse_known_args(["train", "--config", "c.yaml", "a.b=1", "--out", "o", "c.d=2"])
    assert args.overrides == ["a.b=1"] and extra == ["c.d=2"]  # argparse alone stops at --out; main joins them
    with pytest.raises(SystemExit):
        main(["train", "--config", str(SMOKE), "--out", str(out), "--no-such-flag"])
