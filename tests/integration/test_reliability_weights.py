"""Every reader of weights checks the digest recorded when they were written (`verify_weights`), and
weights that are damaged, truncated or of another model size are named, never a traceback."""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import pytest

from test_trainer import SMOKE, write_nwm_dataset  # noqa: E402

from arforcing.cli import main
from arforcing.training.checkpoint import resolve_checkpoint
from arforcing.utils.digest import CorruptWeightsError, recorded_digest, verify_weights


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 2-step smoke run (CDiT-N/2, pixel latents) on a tiny NWM-format dataset, trained once."""
    base = tmp_path_factory.mktemp("tiny_run")
    root = write_nwm_dataset(base / "data", n_traj=2, T=20)
    out = base / "run"
    args = train_args(root, out) + ["train.max_steps=2"]
    assert main(args) == 0
    return root, out


def train_args(root, out, *extra):
    return ["train", "--config", str(SMOKE), "--out", str(out), f"data.root={root}", "data.datasets=[recon]",
            "objective.name=parallel", "checkpoint.every=2", "log.progress=false", "log.tensorboard=false",
            "train.batch_size=4", *extra]


@pytest.fixture
def run(tiny, tmp_path):
    """A private copy of the tiny run."""
    root, out = tiny
    copy = tmp_path / "run"
    shutil.copytree(out, copy, symlinks=True)
    return root, copy


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, valid header: only the digest can tell
    path.write_bytes(bytes(data))


def refused(capsys, code, *names):
    err = capsys.readouterr().err
    assert code == 1, err
    assert "SHA-256 differs" in err and "Traceback" not in err, err
    for name in names:
        assert name in err, err
    return err


def test_a_flipped_byte_is_refused_by_eval_init_path_and_model_info(run, tmp_path, capsys):
    root, out = run
    ema = resolve_checkpoint(out) / "ema.safetensors"
    flip_byte(ema)
    code = main(["eval", "visual", "--checkpoint", str(out), "--data", str(root), "--dataset", "recon",
                 "--out", str(tmp_path / "eval")])
    err = refused(capsys, code, str(ema), "state.json", "previous-valid")
    assert not (tmp_path / "eval").exists() or not list((tmp_path / "eval").rglob("*.json")), err
    code = main(train_args(root, tmp_path / "fork", "train.max_steps=1", "init.kind=ours", f"init.path={out}"))
    refused(capsys, code, str(ema))
    assert not (tmp_path / "fork" / "checkpoints").exists()
    refused(capsys, main(["model", "info", str(out)]), str(ema))
    refused(capsys, main(["model", "info", str(ema.parent)]), str(ema))


def test_the_digest_is_recorded_for_every_reader(run):
    _, out = run
    step = resolve_checkpoint(out)
    record = recorded_digest(step / "ema.safetensors")
    assert record.manifest == step / "state.json"
    assert json.loads((step / "config.json").read_text())["files"]["ema.safetensors"]["sha256"] == record.sha256
    assert verify_weights(step / "ema.safetensors") == record.sha256


def test_a_model_directory_records_and_checks_its_digests(tmp_path, capsys):
    from arforcing.models import CDiT_models
    from arforcing.models.checkpoint import load_model, save_model

    model = CDiT_models["CDiT-N/2"](input_size=8, context_size=2, in_channels=4)
    save_model(tmp_path / "m", model, ema=model)
    load_model(tmp_path / "m")
    flip_byte(tmp_path / "m" / "ema.safetensors")
    with pytest.raises(CorruptWeightsError, match=r"ema\.safetensors: SHA-256 differs .* config\.json"):
        load_model(tmp_path / "m")
    load_model(tmp_path / "m", which="model")  # the intact file still loads
    refused(capsys, main(["model", "info", str(tmp_path / "m")]), "ema.safetensors")


def test_a_hub_cache_file_is_checked_against_its_blob_name(tmp_path):
    import hashlib

    blob_dir, snap = tmp_path / "models--u--r" / "blobs", tmp_path / "models--u--r" / "snapshots" / "abc"
    blob_dir.mkdir(parents=True)
    snap.mkdir(parents=True)
    data = b"weights" * 100
    blob = blob_dir / hashlib.sha256(data).hexdigest()
    blob.write_bytes(data)
    (snap / "model.safetensors").symlink_to(Path("../../blobs") / blob.name)
    assert verify_weights(snap / "model.safetensors") == blob.name
    flip_byte(blob)
    with pytest.raises(CorruptWeightsError, match="download it again"):
        verify_weights(snap / "model.safetensors")


def test_damaged_world_metrics_and_policy_weights_are_refused(tmp_path):
    from arforcing.policies import build_policy, get_policy_config
    from arforcing.policies.checkpoint import load_policy, save_policy

    config = get_policy_config("gnm-cpu")
    save_policy(tmp_path / "p", build_policy(config), config)
    load_policy(tmp_path / "p")
    flip_byte(tmp_path / "p" / "model.safetensors")
    with pytest.raises(CorruptWeightsError, match=r"model\.safetensors: SHA-256 differs"):
        load_policy(tmp_path / "p")


# ----------------------------------------------------------------------------- truncated, other sizes
def test_truncated_weights_through_a_run_dir_are_named(run, tmp_path, capsys):
    root, out = run
    ema = resolve_checkpoint(out) / "ema.safetensors"
    ema.write_bytes(ema.read_bytes()[:100])
    code = main(["eval", "visual", "--checkpoint", str(out), "--data", str(root), "--dataset", "recon",
                 "--out", str(tmp_path / "eval")])
    err = capsys.readouterr().err
    assert code == 1 and f"{ema}: 100 bytes, state.json records" in err and "Traceback" not in err


def test_unrecorded_truncated_weights_are_named(run, tmp_path, capsys):
    root, out = run
    step = resolve_checkpoint(out)
    state = json.loads((step / "state.json").read_text())
    del state["files"]  # as written before digests were recorded
    (step / "state.json").write_text(json.dumps(state))
    cfg = json.loads((step / "config.json").read_text())
    del cfg["files"]
    (step / "config.json").write_text(json.dumps(cfg))
    (step / "ema.safetensors").write_bytes((step / "ema.safetensors").read_bytes()[:100])
    code = main(["eval", "visual", "--checkpoint", str(out), "--data", str(root), "--dataset", "recon",
                 "--out", str(tmp_path / "eval")])
    err = capsys.readouterr().err
    assert code == 2 and "not a readable safetensors file" in err and "Traceback" not in err


def test_weights_of_another_model_size_are_named(run, tmp_path, capsys):
    root, out = run
    code = main(train_args(root, tmp_path / "fork", "train.max_steps=1", "init.kind=ours", f"init.path={out}",
                           "model.name=CDiT-S/2"))
    err = capsys.readouterr().err
    assert code == 2 and "weights do not match the model" in err and "model.name = CDiT-S/2" in err, err
    assert "Traceback" not in err
    # a run whose config.yaml claims another size than its weights: eval names the weights file
    step = resolve_checkpoint(out)
    text = (step / "config.yaml").read_text().replace("CDiT-N/2", "CDiT-S/2")
    (step / "config.yaml").write_text(text)
    code = main(["eval", "visual", "--checkpoint", str(out), "--data", str(root), "--dataset", "recon",
                 "--out", str(tmp_path / "eval")])
    err = capsys.readouterr().err
    assert code == 2 and f"{step / 'ema.safetensors'}: weights do not match the model" in err, err


def test_model_info_refuses_a_config_that_contradicts_the_weights(run, capsys):
    _, out = run
    step = resolve_checkpoint(out)
    cfg = json.loads((step / "config.json").read_text())
    cfg["kwargs"]["hidden_size"] = 96
    (step / "config.json").write_text(json.dumps(cfg))
    assert main(["model", "info", str(out)]) == 2
    err = capsys.readouterr().err
    assert "weights do not match the model" in err and "config.json" in err and "Traceback" not in err


def test_model_info_accepts_a_run_directory(run, capsys):
    _, out = run
    assert main(["model", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["path"] == str(resolve_checkpoint(out)) and set(info["sha256"]) == {"model.safetensors",
                                                                                   "ema.safetensors"}


# ----------------------------------------------------------------------------- writing
def test_disk_full_inside_safetensors_is_a_named_error(run, monkeypatch, capsys):
    from safetensors import SafetensorError

    root, out = run

    def full(*args, **kwargs):
        raise SafetensorError('Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: '
                              '"No space left on device" })')

    monkeypatch.setattr("safetensors.torch.save_file", full)
    code = main(train_args(root, out, "train.max_steps=4"))
    err = capsys.readouterr().err
    assert code == 1 and "disk full while writing" in err and "Traceback" not in err, err
    assert not list((out / "checkpoints").glob(".tmp-*"))
    assert resolve_checkpoint(out).name == "step_00000002"


def test_another_write_failure_inside_safetensors_is_an_os_error(tmp_path, monkeypatch):
    from safetensors import SafetensorError

    from arforcing.utils.io import atomic_save_safetensors

    monkeypatch.setattr("safetensors.torch.save_file", lambda *a, **k: (_ for _ in ()).throw(SafetensorError("x")))
    with pytest.raises(OSError, match=r"cannot write .*w\.safetensors") as err:
        atomic_save_safetensors(tmp_path / "w.safetensors", {})
    assert err.value.errno == errno.EIO and not list(tmp_path.iterdir())
