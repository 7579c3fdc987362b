"""Command-line conventions shared by every entry point (opener, python -m firmware_py, python -m vehicle_sim):
the one-line argparse, the types every numeric option takes its value through (NaN, infinities and
values out of the stated range are refused in one line, exit 2), and the top-level error handler.

It lives in ``dbc.common`` because the ECU process may import only ``dbc`` and
``firmware_py``, and the plant's node none of ``firmware_py``: both sit above ``dbc``.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import Any, NoReturn

from dbc.common.errors import EXIT_INTERRUPTED, EXIT_OK, OpenerError


def project_version() -> str:
    """The project's version, from the installed metadata (pyproject.toml is its one source); read
    when asked, so no package's import pays for the metadata scan."""
    from importlib import metadata

    try:
        return metadata.version("opener-hil")
    except metadata.PackageNotFoundError:  # a source tree never installed (pip install -e . makes it one)
        return "0+unknown"


def version_line() -> str:
    """The project's version, and the versions a bug report needs beside it."""
    import platform
    from importlib import metadata

    try:
        pycan = metadata.version("python-can")
    except metadata.PackageNotFoundError:
        pycan = "?"
    return f"opener-hil {project_version()} (python-can {pycan}, Python {platform.python_version()})"


class _VersionAction(argparse.Action):
    """``--version``, its line computed only when asked (importlib.metadata is slow to load)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_line())  # stdout, as argparse's own version action
        parser.exit(0)


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (what is wrong, where to look), like every
    other error of the project; ``--help`` still shows the full usage. Every program and
    subcommand has ``--version``."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.add_argument("--version", action=_VersionAction, help="print the version and exit")

    def error(self, message: str) -> NoReturn:
        # "argument --duration: must be > 0 ..." (a numeric type below) reads "--duration must be > 0 ..."
        flag, sep, rest = message.partition(": must ")
        if sep and flag.startswith("argument ") and ":" not in flag:
            message = f"{flag.removeprefix('argument ')} must {rest}"
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# -- numeric option types ------------------------------------------------------------------
# Every numeric option of every program takes its value through one of these: NaN, an infinity or
# a value outside the stated range is refused by argparse in one line (exit 2), before anything
# starts. The bounds each option uses are named constants next to it (docs/robustness.md).
MAX_DURATION_S = 86400.0      # a day: the longest shipped cycle is 2474 s, 35 times less
MAX_SEED = 2**32 - 1          # numpy's seed words are 32 bits; a seed is a whole number in 0..2^32-1


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _shown(text: str) -> str:
    s = repr(str(text))
    return s if len(s) <= 40 else s[:40] + "...'"


def finite_float(lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False, unit: str = "") -> Callable[[str], float]:
    """An argparse ``type``: a finite number in [lo, hi] (``lo_open``: in (lo, hi])."""
    u = f" {unit}" if unit else ""
    if lo_open and lo == 0:
        rng = f"be > 0 and at most {_fmt(hi)}{u}"
    else:
        rng = f"be a finite number in {'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}]{u}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v) or not (v > lo if lo_open else v >= lo) or v > hi:
            raise argparse.ArgumentTypeError(f"must {rng}, got {_shown(text)}")
        return v

    parse.__name__ = "number"
    return parse


def positive_float(hi: float, unit: str = "") -> Callable[[str], float]:
    """An argparse ``type``: a finite number in (0, hi]."""
    return finite_float(0.0, hi, lo_open=True, unit=unit)


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type``: a whole number in [lo, hi] (decimal digits, as int() reads them)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except (TypeError, ValueError):
            v = None
        if v is None or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be a whole number in {lo}..{hi}, got {_shown(text)}")
        return v

    parse.__name__ = "whole number"
    return parse


def positive_int(hi: int) -> Callable[[str], int]:
    """An argparse ``type``: a whole number in 1..hi."""
    return int_in(1, hi)


def seed_int() -> Callable[[str], int]:
    """An argparse ``type``: a random seed, 0..MAX_SEED."""
    return int_in(0, MAX_SEED)


def number_list(lo: float, hi: float, max_count: int, lo_open: bool = False, integer: bool = False,
                unit: str = "") -> Callable[[str], list]:
    """An argparse ``type``: a comma list of 1..max_count numbers, each as finite_float/int_in checks it."""
    one = int_in(int(lo), int(hi)) if integer else finite_float(lo, hi, lo_open, unit)

    def parse(text: str) -> list:
        items = [x for x in str(text).split(",") if x.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"must be a comma list of numbers, got {_shown(text)}")
        if len(items) > max_count:
            raise argparse.ArgumentTypeError(f"must be at most {max_count} values, got {len(items)}")
        try:
            return [one(x.strip()) for x in items]
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentTypeError(f"{exc} (in {_shown(text)})") from None

    parse.__name__ = "list"
    return parse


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
