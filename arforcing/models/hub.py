"""Checkpoints on the Hugging Face hub: NWM's published weights and our own model directories.

NWM's CDiT checkpoints are `.pth.tar` files in the gated repository `facebook/nwm` (the
CDiT-XL/2 one is `cdit_xl_100000.pth.tar`). `nwm_checkpoint_file` fetches one with
`hf_hub_download` into the normal hub cache (`HF_HOME` / `HF_HUB_CACHE`), honouring
`HF_HUB_OFFLINE`; a local file is used as it is.

Our model directories (`config.json` + `model.safetensors` [+ `ema.safetensors`], see
`checkpoint.py`) are what a hub repository holds, so `PretrainedCDiT` plugs them into the hub's
standard `ModelHubMixin`: `PretrainedCDiT.from_pretrained("user/repo" or a directory)`,
`model.save_pretrained(dir)` and `model.push_to_hub("user/repo")`.

When the hub cannot be reached -- offline, no access to the gated repository, a name that does
not exist -- the error says so at once, with the command that downloads the file and where to
put it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch

from arforcing.models.cdit import CDiT, CDiTConfig
from arforcing.models.checkpoint import (
    CONFIG_FILE, MODEL_FILE, CheckpointError, check_state_dict, read_model_config, save_model,
)

NWM_REPO = "facebook/nwm"
NWM_FILES = {  # the published CDiT checkpoints in facebook/nwm (100k training steps)
    "CDiT-S/2": "cdit_s_100000.pth.tar",
    "CDiT-B/2": "cdit_b_100000.pth.tar",
    "CDiT-L/2": "cdit_l_100000.pth.tar",
    "CDiT-XL/2": "cdit_xl_100000.pth.tar",
}
NWM_DEFAULT_FILE = NWM_FILES["CDiT-XL/2"]
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


class HubUnavailableError(CheckpointError, FileNotFoundError):
    """A hub file that cannot be had now; the message says what to download and where to put it."""


def looks_like_repo_id(text: str) -> bool:
    """`owner/name` with no path of that name on disk (a local path always wins), and whose `owner`
    is no local directory either: `runs/nonexistent` next to a `runs/` folder is a missing local
    run, not a hub repository."""
    return bool(_REPO_ID.match(text)) and not Path(text).exists() and not Path(text.split("/", 1)[0]).is_dir()


def _instructions(repo_id: str, filename: str | None, local_hint: str) -> str:
    what = f"{repo_id} {filename}" if filename else repo_id
    gated = (f" The repository is gated: accept its terms at https://huggingface.co/{repo_id} and log in with "
             "`hf auth login` (or set HF_TOKEN) first." if repo_id == NWM_REPO else "")
    return (f"On a machine with access run `hf download {what}` (it fills the hub cache, "
            f"{_cache_dir()}; copy that folder here or point HF_HUB_CACHE at it), or "
            f"`hf download {what} --local-dir DIR` and {local_hint}.{gated}")


def _cache_dir() -> str:
    from huggingface_hub import constants

    return str(constants.HF_HUB_CACHE)


def _hub_error(err: Exception, repo_id: str, filename: str | None, local_hint: str) -> HubUnavailableError:
    from huggingface_hub.errors import (
        EntryNotFoundError, GatedRepoError, LocalEntryNotFoundError, RepositoryNotFoundError,
    )

    target = f"{repo_id}/{filename}" if filename else repo_id
    if isinstance(err, GatedRepoError):
        why = f"{target}: no access to the gated repository {repo_id} with the current token"
    elif isinstance(err, RepositoryNotFoundError):
        why = f"{target}: repository {repo_id!r} not found on the hub (or private and the token has no access)"
    elif isinstance(err, LocalEntryNotFoundError):
        offline = os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0", "false", "False")
        why = (f"{target}: not in the hub cache {_cache_dir()} and "
               + ("HF_HUB_OFFLINE is set" if offline else "the hub cannot be reached"))
    elif isinstance(err, EntryNotFoundError):
        why = f"{target}: no such file in {repo_id}"
    else:
        why = f"{target}: download failed ({type(err).__name__}: {err})"
    return HubUnavailableError(f"{why}. {_instructions(repo_id, filename, local_hint)}")


def hub_file(repo_id: str, filename: str, *, revision: str | None = None, cache_dir: str | os.PathLike | None = None,
             local_hint: str = "pass DIR/<file> instead of the repository id") -> Path:
    """`hf_hub_download` one file (normal cache, HF_HUB_OFFLINE honoured) -> its local path."""
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(repo_id, filename, revision=revision, cache_dir=cache_dir))
    except Exception as err:  # every failure becomes one message with the way out
        from huggingface_hub.errors import HFValidationError

        if isinstance(err, HFValidationError):
            raise ValueError(f"{repo_id!r}: not a hub repository id ({err})") from err
        raise _hub_error(err, repo_id, filename, local_hint) from err


def nwm_checkpoint_file(source: str | os.PathLike, filename: str = NWM_DEFAULT_FILE, *,
                        revision: str | None = None, cache_dir: str | os.PathLike | None = None) -> Path:
    """A local NWM checkpoint: `source` itself if it is a file, else `filename` from hub repo `source`."""
    path = Path(source)
    if path.is_file():
        return path
    if not looks_like_repo_id(str(source)):
        raise FileNotFoundError(f"{source}: no such checkpoint file, and not a hub repository id like {NWM_REPO}")
    return hub_file(str(source), filename, revision=revision, cache_dir=cache_dir,
                    local_hint=f"pass DIR/{filename} to `arforcing model import-nwm`")


def model_dir(source: str | os.PathLike, *, revision: str | None = None,
              cache_dir: str | os.PathLike | None = None) -> Path:
    """A local model directory: `source` if it is one, else the hub snapshot of repository `source`.

    Only config.json and the weights it names are fetched (not the whole repository).
    """
    path = Path(source)
    if path.exists() or not looks_like_repo_id(str(source)):
        return path
    try:
        config = hub_file(str(source), CONFIG_FILE, revision=revision, cache_dir=cache_dir,
                          local_hint="pass DIR as the model")
    except HubUnavailableError as err:
        raise HubUnavailableError(f"{source}: no such local directory, and as a hub repository: {err}") from err
    _, raw = read_model_config(config.parent)
    for name in {MODEL_FILE, raw.get("ema_file") or MODEL_FILE}:
        hub_file(str(source), name, revision=revision, cache_dir=cache_dir, local_hint="pass DIR as the model")
    return config.parent


try:
    from huggingface_hub import ModelHubMixin
except ImportError:  # pragma: no cover - huggingface_hub comes with diffusers
    ModelHubMixin = object  # type: ignore[misc,assignment]


class PretrainedCDiT(CDiT, ModelHubMixin, library_name="arforcing", tags=["navigation-world-model", "cdit"]):
    """A CDiT that loads from and saves to the hub in our model-directory format.

    `from_pretrained(repo_or_dir, which="ema"|"model", device="cpu")` reads the EMA weights by
    default (what evaluation uses) and fails if the directory has none; `save_pretrained` /
    `push_to_hub` write `config.json` + `model.safetensors` with the weights of this module,
    marked as EMA weights when they were loaded as such.
    """

    _weights_are_ema = False

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | Path, **kwargs: Any) -> "PretrainedCDiT":
        try:
            return super().from_pretrained(pretrained_model_name_or_path, **kwargs)
        except HubUnavailableError:
            raise
        except Exception as err:
            if not type(err).__module__.startswith("huggingface_hub"):
                raise
            # the mixin's own config.json download failed
            raise _hub_error(err, str(pretrained_model_name_or_path), CONFIG_FILE, "pass DIR as the model") from err

    def _save_pretrained(self, save_directory: Path) -> None:
        save_model(save_directory, self, self.config, ema_is_model=self._weights_are_ema,
                   metadata={"saved_by": "PretrainedCDiT.save_pretrained"})

    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: str | None = None, cache_dir: Any = None,
                         force_download: bool = False, local_files_only: bool = False, token: Any = None,
                         which: str = "ema", device: str | torch.device = "cpu", **_hub_kwargs: Any) -> "PretrainedCDiT":
        from arforcing.models.checkpoint import read_weights

        directory = model_dir(model_id, revision=revision, cache_dir=cache_dir)
        config, raw = read_model_config(directory)
        if which == "ema" and not raw.get("ema_file"):
            raise CheckpointError(f"{directory}: saved without EMA weights; use which='model'")
        if which not in ("ema", "model"):
            raise ValueError(f"which must be 'ema' or 'model', got {which!r}")
        file = directory / (raw["ema_file"] if which == "ema" else MODEL_FILE)
        if not file.is_file():
            raise FileNotFoundError(f"{file}: weights file listed in {directory / CONFIG_FILE} is missing")
        # digest checked against config.json's record and, for a download, the hub cache's blob name
        return cls.from_config(config, read_weights(file), str(file), device=device, ema=which == "ema")

    @classmethod
    def from_config(cls, config: CDiTConfig, state_dict: dict, source: str, *, device: str | torch.device = "cpu",
                    ema: bool = False) -> "PretrainedCDiT":
        """Build on the meta device and assign `state_dict` (checked against the config first)."""
        with torch.device("meta"):
            model = cls(**config.to_dict())
        check_state_dict(model, state_dict, source)
        model.load_state_dict(state_dict, strict=True, assign=True)
        model._weights_are_ema = ema
        return model.to(device)


__all__ = ["HubUnavailableError", "NWM_DEFAULT_FILE", "NWM_FILES", "NWM_REPO", "PretrainedCDiT",
           "hub_file", "looks_like_repo_id", "model_dir", "nwm_checkpoint_file"]
