"""The rig's communication matrix: ``opener.dbc`` and what both nodes need to use it.

The DBC file is the single source of truth for frame ids, signals, scaling,
cycle times, E2E data ids, alive counters and CRC bytes; no node writes any of
them down a second time. This package holds the file, a loader with one-line
errors, a fast codec compiled from it (``codec``), the E2E protection
(``e2e``) and the python-can bus options both processes share (``bus``).
"""

from __future__ import annotations

from pathlib import Path

from dbc.errors import OpenerError

DBC_PATH = Path(__file__).with_name("opener.dbc")


class DbcError(OpenerError, ValueError):
    """A DBC file that cannot be used; the message is one line."""


def load_database(path: str | Path | None = None, strict: bool = True):
    """cantools database of the DBC (strict: overlapping or out-of-frame signals are errors)."""
    import cantools  # deferred: cantools costs ~0.4 s to import; only loading a DBC file needs it

    path = Path(path) if path is not None else DBC_PATH
    try:
        return cantools.database.load_file(str(path), database_format="dbc", strict=strict)
    except FileNotFoundError:
        raise DbcError(f"{path}: no such DBC file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DbcError(f"{path}: cannot read DBC file ({exc})") from None
    except Exception as exc:  # cantools raises ParseError, Error, ValueError, ... on bad content
        msg = " ".join(str(exc).split())
        raise DbcError(f"{path}: malformed DBC ({msg[:300]})") from None
