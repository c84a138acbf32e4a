"""The `arforcing` command line: subcommands only, no logic.

Each module in `arforcing.commands` defines `register(subparsers)`, which adds one top-level
subcommand (e.g. `data`, `world`, `train`) whose parser sets `func` to a callable taking the
parsed arguments and returning an exit code. New subcommands appear by adding a module there.

Exit codes: 0 success; 1 a run-time failure (non-finite loss, disk full, out of memory, an I/O
error, a weight file damaged after it was written), reported as one message; 2 a usage or input
error (bad arguments, a missing or malformed file, a refused run directory), reported as one
message naming the file, field or value. Any other
exception is a bug and shows its traceback. `arforcing --debug COMMAND ...` shows the traceback of
every error.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import traceback

from arforcing import __version__, commands
from arforcing.commands import CLIError


EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
# input errors: the arguments or the files they name are wrong (OSError subclasses before OSError)
_INPUT_ERRORS = (CLIError, ValueError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
                 PermissionError)


def exit_code(err: BaseException) -> int | None:
    """2 for an input error, 1 for a run-time failure, None for a bug (see the module docstring).

    An error class may say which it is with an `exit_code` attribute (a weight file whose digest
    differs from its record is a run-time failure, though it is a ValueError)."""
    own = getattr(type(err), "exit_code", None)
    if own in (EXIT_FAILURE, EXIT_USAGE):
        return own
    if isinstance(err, _INPUT_ERRORS):
        return EXIT_USAGE
    names = {cls.__name__ for cls in type(err).__mro__}
    if isinstance(err, (OSError, MemoryError)) or "OutOfMemoryError" in names:  # incl. torch's CUDA OOM
        return EXIT_FAILURE
    return None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arforcing",
        description="Navigation world models trained with AR Forcing (see README.md).",
    )
    parser.add_argument("--version", action="version", version=f"arforcing {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of every error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):  # a helper of other command modules, not a command
            continue
        module = importlib.import_module(f"arforcing.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # `section.field=value` overrides may come before, between or after the options
        positional = getattr(args, "overrides_anywhere", False) and isinstance(getattr(args, "overrides", None), list)
        if positional and all("=" in a and not a.startswith("-") for a in extra):
            args.overrides = [*args.overrides, *extra]
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"arforcing {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        code = exit_code(err)
        if code is None:
            raise  # a bug: the traceback is what a report needs
        if args.debug:
            traceback.print_exc()
        # input errors and run-time failures carry a message that names the problem
        print(f"arforcing {args.command}: error: {err}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
