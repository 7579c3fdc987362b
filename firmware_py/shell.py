"""Command-line conventions shared by every entry point (opener, python -m firmware_py, python -m vehicle_sim).

It lives in ``firmware_py`` because the ECU process may import only ``dbc`` and
``firmware_py``, and every other program may import ``firmware_py``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, Callable

from dbc.errors import EXIT_INTERRUPTED, EXIT_OK, OpenerError


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (what is wrong, where to look), like every
    other error of the project; ``--help`` still shows the full usage."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_debug_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", help="on an error, show the traceback instead of one line")


def run_main(prog: str, func: Callable[[Any], int | None], args: Any, debug: bool = False) -> int:
    """A program's top-level handler: ``func(args)``, its exit status returned.

    An ``OpenerError`` (every expected failure) prints ``<prog>: error: <message>`` as one
    line on stderr and returns the error's ``code``; Ctrl-C prints ``<prog>: interrupted`` and
    returns 130; a closed pipe (``opener cycles | head``) returns 0. With ``debug`` the
    first two are raised again, for the traceback. Anything else is a bug and keeps its
    traceback."""
    try:
        return int(func(args) or 0)
    except OpenerError as exc:
        if debug:
            raise
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK
