"""The one TOML reader of every input file the project reads as TOML, and the checks they share.

The plant parameters, the ECU calibration, a fault scenario and a course are
all TOML a user may hand in; all of them are read here, so each gets the same
defences before its loader looks at a single value:

* the file is read through a size cap (``MAX_TOML_BYTES``), never whole
  whatever its size (a 10 GB file or ``/dev/zero`` costs one capped read);
* every way ``tomllib`` can fail is one line: bad syntax, bad UTF-8, an
  integer of more than 4300 digits (ValueError), nesting deep enough to
  exhaust the parser's recursion (RecursionError);
* a dotted key of more than ``MAX_KEY_PARTS`` parts is refused before
  parsing: tomllib takes time quadratic in a key's parts (20 000 parts, 40 kB,
  take 23 s), and no key nested within ``MAX_TOML_DEPTH`` needs that many;
* the parsed document is walked (iteratively) and refused if it nests deeper
  than ``MAX_TOML_DEPTH`` (deep dotted keys parse without recursion but break
  any later ``repr``) or holds an integer beyond the float range (which every
  loader would turn into a float: OverflowError).

What the values mean, their types and ranges, stays with each loader;
``check_keys`` and ``brief`` are the pieces they share for that. ``dbc`` is
the bottom layer, so every package may import this module.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path
from typing import Any

# The largest shipped TOML file is firmware_py/cal/ecu.toml, 7.4 kB; 256 KiB is 35x that.
# tomllib is pure Python: the slowest 256 KiB found (one array of 128 000 numbers) parses
# in ~1 s on a loaded 2-core machine, linear in the size.
MAX_TOML_BYTES = 256 << 10
# Tables and arrays nested in each other, the document itself not counted. The shipped
# files go 3 deep (ecu.toml: [supervision] > [supervision.plausible] > a [min, max] array).
MAX_TOML_DEPTH = 8
# Parts of one dotted key (a.b.c has 3): 2x what MAX_TOML_DEPTH lets a key use. Counted
# in the raw text, so a text value of more than 16 dot-separated words is refused too.
MAX_KEY_PARTS = 16
# The longest value shown in an error message (the rest is elided): one line stays readable.
BRIEF_CHARS = 60

_FLOAT_MAX = sys.float_info.max
# What may stand between two dots of a dotted key: a bare key or a one-line quoted one.
_KEY_PART = re.compile(r"""[ \t]*(?:[A-Za-z0-9_-]+|"[^"\\\n]*"|'[^'\n]*')[ \t]*""")


def brief(value: Any, limit: int = BRIEF_CHARS) -> str:
    """``repr(value)`` cut to ``limit`` characters, for a one-line message."""
    try:
        text = repr(value)
    except (RecursionError, ValueError):  # a structure too deep, an int too long to print
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def label(key: Any, limit: int = BRIEF_CHARS) -> str:
    """A key as a message shows it: as written when printable and short, else its cut ``repr``."""
    text = str(key)
    return text if text.isprintable() and len(text) <= limit else brief(text, limit)


def one_line(exc: BaseException, limit: int = 200) -> str:
    """An exception's message on one line, at most ``limit`` characters."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_capped(path: str | Path, what: str, error_cls: type[Exception], max_bytes: int = MAX_TOML_BYTES) -> bytes:
    """The bytes of ``path``, refused in one line if it cannot be read or holds more than ``max_bytes``."""
    try:
        with open(path, "rb") as f:
            raw = f.read(max_bytes + 1)
    except OSError as exc:
        raise error_cls(f"{path}: cannot read {what} ({exc.strerror or one_line(exc)})") from None
    if len(raw) > max_bytes:
        raise error_cls(f"{path}: {what} is larger than {max_bytes} bytes: not a file this program reads")
    return raw


def check_tree(data: Any, src: str, error_cls: type[Exception], max_depth: int = MAX_TOML_DEPTH) -> None:
    """Refuse a parsed document (TOML or JSON) nested deeper than ``max_depth`` or holding an
    integer beyond the float range; iterative, so no depth of input can exhaust the stack."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:
        node, where, depth = stack.pop()
        if isinstance(node, (dict, list)):
            if depth > max_depth:
                raise error_cls(f"{src}: {where}: nested more than {max_depth} tables or arrays deep")
            items = node.items() if isinstance(node, dict) else enumerate(node)
            for k, v in items:
                if isinstance(node, dict):
                    child = f"{where}.{label(k)}" if where else label(k)
                else:
                    child = f"{where}[{k}]"
                stack.append((v, child, depth + 1))
        elif isinstance(node, int) and not isinstance(node, bool) and abs(node) > _FLOAT_MAX:
            raise error_cls(f"{src}: {where}: integer of {len(str(abs(node)))} digits is beyond the range of a number")


def longest_dotted_run(text: str) -> int:
    """The most parts of any dotted run ``x.y.z`` in ``text`` (an upper bound on its keys'
    parts); linear in the text's length."""
    longest = run = 0
    for piece in text.split("."):
        run = run + 1 if _KEY_PART.fullmatch(piece) else 0
        longest = max(longest, run)
    return longest + 1


def parse_toml(raw: bytes, src: str, error_cls: type[Exception], invalid: str = "not valid TOML",
               max_depth: int = MAX_TOML_DEPTH) -> dict[str, Any]:
    """Parse TOML bytes; every failure is ``error_cls`` with one line (``src: invalid (why)``)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error_cls(f"{src}: {invalid} ({one_line(exc)})") from None
    if longest_dotted_run(text) > MAX_KEY_PARTS:
        raise error_cls(f"{src}: {invalid} (a dotted key or text of more than {MAX_KEY_PARTS} parts)")
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise error_cls(f"{src}: {invalid} (nested too deeply to parse)") from None
    except ValueError as exc:  # TOMLDecodeError, an integer of more than 4300 digits
        why = "an integer of more than 4300 digits" if "integer string conversion" in str(exc) else one_line(exc)
        raise error_cls(f"{src}: {invalid} ({why})") from None
    check_tree(data, src, error_cls, max_depth)
    return data


def load_toml(path: str | Path, what: str, error_cls: type[Exception], max_bytes: int = MAX_TOML_BYTES,
              invalid: str = "not valid TOML", max_depth: int = MAX_TOML_DEPTH) -> dict[str, Any]:
    """Read and parse a TOML input file through every cap above; ``error_cls`` in one line."""
    return parse_toml(read_capped(path, what, error_cls, max_bytes), str(path), error_cls, invalid, max_depth)


def check_keys(table: dict, allowed, where: str, error_cls: type[Exception], src: str = "") -> None:
    """Refuse a key of ``table`` not in ``allowed``: one line naming the key and the allowed ones.

    A misspelt key that is silently ignored is a check silently dropped."""
    allowed = tuple(allowed)
    for key in table:
        if key not in allowed:
            prefix = f"{src}: " if src else ""
            name = f"{where}.{label(key)}" if where else label(key)
            raise error_cls(f"{prefix}unknown key {name} (allowed: {', '.join(allowed)})")
