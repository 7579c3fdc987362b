"""The project's one error family, and the exit statuses every program reports it with.

Every expected failure - a bad file, a bad option, a bus that is not there, a
run that could not go on - raises an ``OpenerError`` subclass whose message is
one line; each program's top-level handler (``dbc.common.cli.run_main``)
prints it and exits with its ``code``. Anything else that escapes is a bug and
keeps its traceback. It lives in ``dbc`` because that is the bottom layer:
every package may import it.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILED = 1        # the run could not go on (a node died, the lock-step stopped, a replay mismatched)
EXIT_USAGE = 2         # bad input: nothing was started
EXIT_LOG_LOST = 4      # the run completed but its log could not be written
EXIT_INTERRUPTED = 130  # Ctrl-C / SIGINT (128 + 2, as a shell reports it)


class OpenerError(Exception):
    """An expected failure: a one-line message and the exit status it ends a program with."""

    code = EXIT_USAGE

    def __init__(self, message: str, code: int | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code


class UsageError(OpenerError, ValueError):
    """A command-line value that cannot be used (exit 2)."""
