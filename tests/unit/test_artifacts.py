"""The artifact layer: one manifest format, one resolver for every kind of directory, 0.1's spellings."""

import json
import os

import pytest
import torch
from toys import perturbed_cdit

from arforcing.models.checkpoint import load_model, save_model
from arforcing.utils.artifacts import (
    KINDS, CheckpointError, NotAnArtifactError, check_format, format_string, manifest, resolve, resolve_checkpoint,
)


def _write(directory, name, doc, *weights):
    directory.mkdir(parents=True, exist_ok=True)
    (directory / name).write_text(json.dumps(doc))
    for file in weights:
        (directory / file).write_bytes(b"")
    return directory


def _run(tmp_path, config=None, steps=(1, 2)):
    """A run directory: checkpoints/step_N/ (state.json, weights, config.json if given), latest -> the last."""
    root = tmp_path / "run" / "checkpoints"
    for step in steps:
        step_dir = _write(root / f"step_{step:08d}", "state.json", {**manifest("checkpoint"), "step": step},
                          "model.safetensors", "ema.safetensors")
        if config is not None:
            (step_dir / "config.json").write_text(json.dumps(config))
    os.symlink(f"step_{steps[-1]:08d}", root / "latest")
    return tmp_path / "run"


def test_the_format_string_and_its_check():
    assert format_string("cdit") == "arforcing.cdit/1" and manifest("policy", policy={}) == {
        "format": "arforcing.policy/1", "policy": {}}
    assert all(check_format(manifest(kind), kind, "m.json") == kind for kind in KINDS)
    # 0.1's spelling is read as version 1 of the same kind
    assert check_format({"format": "arforcing-cdit", "version": 1}, "cdit", "c.json") == "cdit"
    assert check_format({"format": "arforcing-policy", "version": 1}, ("cdit", "policy"), "c.json") == "policy"
    with pytest.raises(CheckpointError, match=r"^c\.json: field 'format' is 'sd-vae', expected 'arforcing\.cdit/1'$"):
        check_format({"format": "sd-vae"}, "cdit", "c.json")
    with pytest.raises(CheckpointError, match=r"c\.json: field 'format' is None, expected 'arforcing\.cdit/1' or "):
        check_format({}, ("cdit", "policy"), "c.json")
    with pytest.raises(CheckpointError, match=r"c\.json: this is a policy .*not a world model .*--policy"):
        check_format(manifest("policy"), "cdit", "c.json")
    with pytest.raises(CheckpointError, match=r"c\.json: field 'format' names version 7 of cdit; this arforcing "
                                              r"reads 'arforcing\.cdit/1'; it was written by a newer arforcing"):
        check_format({"format": "arforcing.cdit/7"}, "cdit", "c.json")
    with pytest.raises(CheckpointError, match=r"names version 2 of policy"):
        check_format({"format": "arforcing-policy", "version": 2}, "policy", "c.json")


def test_every_kind_of_directory_is_recognised(tmp_path):
    cdit = _write(tmp_path / "m", "config.json", manifest("cdit", ema_file="ema.safetensors"),
                  "model.safetensors", "ema.safetensors")
    art = resolve(cdit / "model.safetensors", "cdit")  # a file of the directory: the directory
    assert (art.kind, art.directory, art.state) == ("cdit", cdit, None)
    assert art.weights("ema") == cdit / "ema.safetensors" and art.manifest == cdit / "config.json"
    policy = _write(tmp_path / "p", "config.json", manifest("policy", policy={}), "model.safetensors")
    art = resolve(policy, "policy")
    assert art.kind == "policy" and set(art.files) == {"model"}
    with pytest.raises(CheckpointError, match="saved without EMA weights; use which='model'"):
        art.weights("ema")
    vae = _write(tmp_path / "v", "tokenizer.json", manifest("learned-vae"))
    (vae / "config.json").write_text("{}")  # diffusers' own config beside ours
    assert resolve(vae, "learned-vae").kind == "learned-vae"
    metrics = _write(tmp_path / "w", "world_metrics.json", manifest("world-metrics"), "world_metrics.safetensors")
    assert resolve(metrics, "world-metrics").weights("model") == metrics / "world_metrics.safetensors"


def test_a_run_and_its_directories_resolve_to_the_latest_step(tmp_path):
    run = _run(tmp_path, config=manifest("cdit", ema_file="ema.safetensors"))
    last = run / "checkpoints" / "step_00000002"
    for path in (run, run / "checkpoints", run / "checkpoints" / "latest", last):
        art = resolve(path, "cdit")
        assert art.kind == "cdit" and art.state["step"] == 2 and art.weights("model").resolve() == (
            last / "model.safetensors").resolve()
    assert resolve(run / "checkpoints" / "step_00000001", "cdit").state["step"] == 1
    assert resolve_checkpoint(run) == last  # what `latest` points to, not the link
    with pytest.raises(CheckpointError, match=r"this is a world model \(CDiT\), not a policy"):
        resolve(run, "policy")


def test_a_step_without_config_json_is_a_plain_checkpoint(tmp_path):
    run = _run(tmp_path)
    assert resolve(run, ("cdit", "checkpoint")).kind == "checkpoint"
    with pytest.raises(NotAnArtifactError, match="not an arforcing run or model directory"):
        resolve(run, "cdit")


def test_an_unknown_directory_lists_what_was_looked_for(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(NotAnArtifactError) as err:
        resolve(tmp_path / "empty", ("cdit", "checkpoint"))
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path / 'empty'}: not an arforcing run or model directory; looked for ")
    assert "config.json with 'format': 'arforcing.cdit/1'" in msg and "checkpoints/latest" in msg and "step_NNNNNNNN" in msg
    with pytest.raises(NotAnArtifactError, match=r"no such world-metrics directory; looked for world_metrics\.json"
                                                 r".*arforcing metrics train"):
        resolve(tmp_path / "nothing", "world-metrics")
    (tmp_path / "garbled").mkdir()
    (tmp_path / "garbled" / "tokenizer.json").write_text("{")
    with pytest.raises(CheckpointError, match=r"tokenizer\.json: not valid JSON"):
        resolve(tmp_path / "garbled", "learned-vae")


def test_a_0_1_model_directory_and_run_still_open(tmp_path):
    """0.1 wrote {"format": "arforcing-cdit", "version": 1} and a state.json without "format"."""
    model, ema = perturbed_cdit(0, input_size=8, context_size=3, in_channels=4), perturbed_cdit(
        1, input_size=8, context_size=3, in_channels=4)
    d = save_model(tmp_path / "old", model, ema=ema)
    raw = json.loads((d / "config.json").read_text())
    raw.update(format="arforcing-cdit", version=1)
    (d / "config.json").write_text(json.dumps(raw))
    got, _ = load_model(d)
    assert all(torch.equal(got.state_dict()[k], v) for k, v in ema.state_dict().items())
    step = tmp_path / "run" / "checkpoints" / "step_00000003"
    step.mkdir(parents=True)
    for f in d.iterdir():
        (step / f.name).write_bytes(f.read_bytes())
    (step / "state.json").write_text(json.dumps({"step": 3, "files": {}}))
    art = resolve(tmp_path / "run", "cdit")
    assert art.kind == "cdit" and art.state == {"step": 3, "files": {}}
