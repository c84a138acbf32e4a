"""Atomic file writes: write to a temporary file in the same directory, fsync, then rename.

A reader (or a resumed run after SIGKILL) therefore sees either the old file or the new one,
never a half-written file. A failed write (a full disk included) removes its temporary file.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


class DiskFullError(OSError):
    """No space left on the device; the message names the file being written."""


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it replaces `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        # mkstemp creates 0600 files; give outputs the permissions a plain open() would.
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    except OSError as err:
        if err.errno == errno.ENOSPC and not isinstance(err, DiskFullError):
            raise DiskFullError(errno.ENOSPC, f"disk full while writing {path} (nothing was replaced)") from err
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def atomic_write_pickle(path: str | os.PathLike, obj: Any) -> None:
    # protocol 4 keeps files readable by the Python versions GNM/NWM tooling uses
    atomic_write_bytes(path, pickle.dumps(obj, protocol=4))


def atomic_save_safetensors(path: str | os.PathLike, tensors: dict, metadata: dict[str, str] | None = None) -> None:
    """`safetensors.torch.save_file`, atomically. safetensors reports write failures as its own
    `SafetensorError`; a full disk becomes `DiskFullError` and any other failure an `OSError`, both
    naming `path` (nothing was replaced)."""
    from safetensors import SafetensorError
    from safetensors.torch import save_file

    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            save_file(tensors, str(tmp), metadata=metadata)
        except SafetensorError as err:
            text = str(err)
            if "No space left" in text or "code: 28" in text or "StorageFull" in text:
                raise DiskFullError(errno.ENOSPC, f"disk full while writing {path} (nothing was replaced)") from err
            raise OSError(errno.EIO, f"cannot write {path} ({text}); nothing was replaced") from err
