"""Hugging Face hub paths, offline: a local directory laid out like the hub cache stands in for
`facebook/nwm` and for a repository holding one of our model directories."""

import argparse
import shutil

import pytest
import torch
from toys import perturbed_cdit

pytest.importorskip("huggingface_hub")
from huggingface_hub import constants  # noqa: E402

from arforcing.cli import main  # noqa: E402
from arforcing.models.checkpoint import load_model, save_model  # noqa: E402
from arforcing.models.hub import NWM_DEFAULT_FILE, PretrainedCDiT, nwm_checkpoint_file  # noqa: E402
from arforcing.utils.hub import HubUnavailableError, looks_like_repo_id  # noqa: E402

KW = dict(input_size=8, context_size=3, in_channels=4)
COMMIT = "0123456789abcdef0123456789abcdef01234567"


def _model(seed):
    return perturbed_cdit(seed, **KW)


def _same(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def snapshot(cache, repo_id, commit=COMMIT):
    """The snapshot folder of `repo_id` in a hub cache (refs/main -> commit), created empty."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(commit)
    snap = repo / "snapshots" / commit
    snap.mkdir(parents=True, exist_ok=True)
    return snap


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    return tmp_path / "hub"


def test_import_nwm_from_hub_cache(cache, tmp_path, capsys):
    model, ema = _model(0), _model(1)
    ckpt = {"model": model.state_dict(), "ema": {"module." + k: v for k, v in ema.state_dict().items()},
            "args": argparse.Namespace(model="CDiT-N/2", context_size=3, image_size=64), "train_steps": 100000}
    torch.save(ckpt, snapshot(cache, "facebook/nwm") / NWM_DEFAULT_FILE)
    assert nwm_checkpoint_file("facebook/nwm") == snapshot(cache, "facebook/nwm") / NWM_DEFAULT_FILE
    out = tmp_path / "nwm_model"
    assert main(["model", "import-nwm", "facebook/nwm", "--out", str(out)]) == 0
    assert NWM_DEFAULT_FILE in capsys.readouterr().out
    loaded, _ = load_model(out)
    assert _same(loaded, ema)


def test_offline_missing_file_says_what_to_download_and_where(cache, tmp_path, capsys):
    with pytest.raises(HubUnavailableError) as err:
        nwm_checkpoint_file("facebook/nwm")
    msg = str(err.value)
    assert f"facebook/nwm/{NWM_DEFAULT_FILE}: not in the hub cache" in msg and "HF_HUB_OFFLINE is set" in msg
    assert f"`hf download facebook/nwm {NWM_DEFAULT_FILE}" in msg and str(cache) in msg
    assert "gated" in msg and "hf auth login" in msg and "--local-dir DIR" in msg
    assert main(["model", "import-nwm", "facebook/nwm", "--out", str(tmp_path / "m")]) == 2
    assert "hf download facebook/nwm" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no such checkpoint file, and not a hub repository id"):
        nwm_checkpoint_file(tmp_path / "missing.pth.tar")


def test_model_dir_round_trip_through_the_mixin(cache, tmp_path):
    ema = _model(2)
    save_model(tmp_path / "ours", _model(3), ema=ema)
    snap = snapshot(cache, "someone/arforcing-cdit")
    for f in (tmp_path / "ours").iterdir():
        shutil.copy(f, snap / f.name)
    assert looks_like_repo_id("someone/arforcing-cdit") and not looks_like_repo_id(str(tmp_path))
    hub_model = PretrainedCDiT.from_pretrained("someone/arforcing-cdit")  # EMA by default
    assert _same(hub_model, ema) and hub_model.config == ema.config
    raw = PretrainedCDiT.from_pretrained("someone/arforcing-cdit", which="model")
    assert _same(raw, _model(3))
    assert _same(load_model("someone/arforcing-cdit")[0], ema)  # every --model argument takes a hub id too
    hub_model.save_pretrained(tmp_path / "saved")  # what push_to_hub uploads
    again = PretrainedCDiT.from_pretrained(str(tmp_path / "saved"))
    assert _same(again, ema) and _same(load_model(tmp_path / "saved")[0], ema)
    with pytest.raises(HubUnavailableError, match="someone/other/config.json: not in the hub cache"):
        PretrainedCDiT.from_pretrained("someone/other")
