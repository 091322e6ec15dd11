"""Errors the `kalm` CLI prints as one line (no traceback)."""


class CliError(Exception):
    """An error the user can fix; `kalm` prints it as one line and exits 2."""
