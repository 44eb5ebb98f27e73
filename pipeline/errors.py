"""The one base of every error that is the user's to fix (bad input data, a damaged run, an
option out of range, a name that is taken): the CLI prints its message, which names the file
or option and what was wrong, and exits with code 2, without a traceback. Library code
raises a subclass; nothing below the CLI turns errors into exit codes."""
from __future__ import annotations


class UserError(ValueError):
    """Bad input or options; the message says which and how to fix it."""

    exit_code = 2

    @property
    def message(self) -> str:
        return str(self)
