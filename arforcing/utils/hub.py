"""Files of Hugging Face hub repositories, through the normal hub cache.

`hub_file(repo, name)` is `hf_hub_download` (cache `HF_HOME` / `HF_HUB_CACHE`, `HF_HUB_OFFLINE`
honoured). When the hub cannot be reached -- offline, no access to a gated repository, a name that
does not exist -- the error says so at once, with the command that downloads the file and where to
put it. `utils.artifacts.resolve` turns a repository id into its cached snapshot with it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from arforcing.utils.artifacts import CheckpointError

_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


class HubUnavailableError(CheckpointError, FileNotFoundError):
    """A hub file that cannot be had now; the message says what to download and where to put it."""


def looks_like_repo_id(text: str) -> bool:
    """`owner/name` with no path of that name on disk (a local path always wins), and whose `owner`
    is no local directory either: `runs/nonexistent` next to a `runs/` folder is a missing local
    run, not a hub repository."""
    return bool(_REPO_ID.match(text)) and not Path(text).exists() and not Path(text.split("/", 1)[0]).is_dir()


def cache_dir() -> str:
    from huggingface_hub import constants

    return str(constants.HF_HUB_CACHE)


def _instructions(repo_id: str, filename: str | None, local_hint: str, gated: bool) -> str:
    what = f"{repo_id} {filename}" if filename else repo_id
    terms = (f" The repository is gated: accept its terms at https://huggingface.co/{repo_id} and log in with "
             "`hf auth login` (or set HF_TOKEN) first." if gated else "")
    return (f"On a machine with access run `hf download {what}` (it fills the hub cache, "
            f"{cache_dir()}; copy that folder here or point HF_HUB_CACHE at it), or "
            f"`hf download {what} --local-dir DIR` and {local_hint}.{terms}")


def hub_error(err: Exception, repo_id: str, filename: str | None, local_hint: str,
              gated: bool = False) -> HubUnavailableError:
    """The failure `err` of a hub download as one message: why, and how to get the file anyway."""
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
        why = (f"{target}: not in the hub cache {cache_dir()} and "
               + ("HF_HUB_OFFLINE is set" if offline else "the hub cannot be reached"))
    elif isinstance(err, EntryNotFoundError):
        why = f"{target}: no such file in {repo_id}"
    else:
        why = f"{target}: download failed ({type(err).__name__}: {err})"
    return HubUnavailableError(f"{why}. {_instructions(repo_id, filename, local_hint, gated)}")


def hub_file(repo_id: str, filename: str, *, revision: str | None = None, cache_dir: str | os.PathLike | None = None,
             local_hint: str = "pass DIR/<file> instead of the repository id", gated: bool = False) -> Path:
    """`hf_hub_download` one file (normal cache, HF_HUB_OFFLINE honoured) -> its local path."""
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(repo_id, filename, revision=revision, cache_dir=cache_dir))
    except Exception as err:  # every failure becomes one message with the way out
        from huggingface_hub.errors import HFValidationError

        if isinstance(err, HFValidationError):
            raise ValueError(f"{repo_id!r}: not a hub repository id ({err})") from err
        raise hub_error(err, repo_id, filename, local_hint, gated) from err
