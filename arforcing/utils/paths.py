"""Names that become paths stay inside their root: the one check for dataset names, trajectory names
and split entries.

A name from a config, a split file, an eval index or the command line must be one path component:
not empty, not `.` or `..`, no `/` or `\\`, no NUL, no surrounding white space, not absolute. A
trajectory directory that is a symbolic link must resolve inside its dataset directory (a
dataset directory itself may be a link: its target is then the root). `PathEscapeError` names
the value, what it was for and where it came from.
"""

from __future__ import annotations

import os
from pathlib import Path


class PathEscapeError(ValueError):
    """A name that would leave its root directory (or is no usable name at all)."""


def check_component(name: object, what: str, where: str | None = None) -> str:
    """`name` if it is a single path component (module docstring), else PathEscapeError."""
    at = f"{where}: " if where else ""
    if not isinstance(name, str) or not name:
        raise PathEscapeError(f"{at}{what} {name!r}: expected a non-empty name")
    if name in (".", ".."):
        raise PathEscapeError(f"{at}{what} {name!r}: '.' and '..' are not names; expected one directory name inside "
                              "its root")
    bad = next((c for c in ("/", "\\", "\0") if c in name), None)
    if bad is not None or os.path.isabs(name):
        shown = {"\0": "NUL"}.get(bad, bad) if bad else "an absolute path"
        raise PathEscapeError(f"{at}{what} {name!r}: contains {shown!r}; expected one directory name inside its root "
                              "(no path separators, no absolute paths)")
    if name != name.strip():
        raise PathEscapeError(f"{at}{what} {name!r}: surrounding white space; expected the directory's exact name")
    return name


def child(root: str | os.PathLike, name: object, what: str, where: str | None = None) -> Path:
    """`root/name`, refused unless `name` is one component and, when `root/name` is a symbolic link,
    it resolves inside `root`."""
    path = Path(root) / check_component(name, what, where)
    if path.is_symlink():
        target, base = path.resolve(), Path(root).resolve()
        if target != base and base not in target.parents:
            at = f"{where}: " if where else ""
            raise PathEscapeError(f"{at}{what} {name!r}: {path} is a symbolic link to {target}, outside {base}; "
                                  "copy the directory in, or link the whole root instead")
    return path


__all__ = ["PathEscapeError", "check_component", "child"]
