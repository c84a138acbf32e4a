"""The `arforcing` command line: subcommands only, no logic.

Each module in `arforcing.commands` defines `register(subparsers)`, which adds one top-level
subcommand (e.g. `data`, `world`, `train`) whose parser sets `func` to a callable taking the
parsed arguments and returning an exit code. New subcommands appear by adding a module there.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from arforcing import __version__, commands


class CLIError(Exception):
    """An error meant for the user: printed without a traceback, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arforcing",
        description="Navigation world models trained with AR Forcing (see README.md).",
    )
    parser.add_argument("--version", action="version", version=f"arforcing {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"arforcing.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (CLIError, FileNotFoundError, FileExistsError, ValueError) as err:
        # Expected user errors (bad paths, bad values) carry a message that names the problem.
        print(f"arforcing {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
