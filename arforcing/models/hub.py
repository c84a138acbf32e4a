"""Checkpoints on the Hugging Face hub: NWM's published weights and our own model directories.

NWM's CDiT checkpoints are `.pth.tar` files in the gated repository `facebook/nwm` (the
CDiT-XL/2 one is `cdit_xl_100000.pth.tar`). `nwm_checkpoint_file` fetches one with
`hf_hub_download` into the normal hub cache (`HF_HOME` / `HF_HUB_CACHE`), honouring
`HF_HUB_OFFLINE`; a local file is used as it is.

Our model directories (`config.json` + `model.safetensors` [+ `ema.safetensors`], see
`checkpoint.py`) are what a hub repository holds, so `PretrainedCDiT` plugs them into the hub's
standard `ModelHubMixin`: `PretrainedCDiT.from_pretrained("user/repo" or a directory)`,
`model.save_pretrained(dir)` and `model.push_to_hub("user/repo")`. Every other reader of a model
takes `user/repo` through `utils.artifacts.resolve`; the downloads and their errors (what to
download and where to put it when the hub cannot be reached) are `utils.hub`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from arforcing.models.cdit import CDiT
from arforcing.models.checkpoint import CONFIG_FILE, cdit_config, load_weights, save_model
from arforcing.utils.artifacts import locate, resolve
from arforcing.utils.hub import HubUnavailableError, hub_error, hub_file, looks_like_repo_id

NWM_REPO = "facebook/nwm"
NWM_FILES = {  # the published CDiT checkpoints in facebook/nwm (100k training steps)
    "CDiT-S/2": "cdit_s_100000.pth.tar",
    "CDiT-B/2": "cdit_b_100000.pth.tar",
    "CDiT-L/2": "cdit_l_100000.pth.tar",
    "CDiT-XL/2": "cdit_xl_100000.pth.tar",
}
NWM_DEFAULT_FILE = NWM_FILES["CDiT-XL/2"]


def nwm_checkpoint_file(source: str | os.PathLike, filename: str = NWM_DEFAULT_FILE, *,
                        revision: str | None = None, cache_dir: str | os.PathLike | None = None) -> Path:
    """A local NWM checkpoint: `source` itself if it is a file, else `filename` from hub repo `source`."""
    path = Path(source)
    if path.is_file():
        return path
    if not looks_like_repo_id(str(source)):
        raise FileNotFoundError(f"{source}: no such checkpoint file, and not a hub repository id like {NWM_REPO}")
    return hub_file(str(source), filename, revision=revision, cache_dir=cache_dir, gated=str(source) == NWM_REPO,
                    local_hint=f"pass DIR/{filename} to `arforcing model import-nwm`")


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
            raise hub_error(err, str(pretrained_model_name_or_path), CONFIG_FILE, "pass DIR as the model") from err

    def _save_pretrained(self, save_directory: Path) -> None:
        save_model(save_directory, self, self.config, ema_is_model=self._weights_are_ema,
                   metadata={"saved_by": "PretrainedCDiT.save_pretrained"})

    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: str | None = None, cache_dir: Any = None,
                         force_download: bool = False, local_files_only: bool = False, token: Any = None,
                         which: str = "ema", device: str | torch.device = "cpu", **_hub_kwargs: Any) -> "PretrainedCDiT":
        artifact = resolve(locate(model_id, ("cdit",), revision=revision, cache_dir=cache_dir), "cdit")
        # digest checked against config.json's record and, for a download, the hub cache's blob name
        model, _ = load_weights(cdit_config(artifact), artifact.weights(which), device, model_class=cls)
        model._weights_are_ema = which == "ema"
        return model


__all__ = ["NWM_DEFAULT_FILE", "NWM_FILES", "NWM_REPO", "PretrainedCDiT", "nwm_checkpoint_file"]
