"""The subcommands of `arforcing` (`arforcing.cli` discovers every module here that defines `register`)."""


class CLIError(Exception):
    """An error meant for the user: printed without a traceback, exit code 2."""
