"""The rig's communication matrix: ``opener.dbc`` and what both nodes need to use it.

The DBC file is the single source of truth for frame ids, signals, scaling,
cycle times, E2E data ids, alive counters and CRC bytes; no node writes any of
them down a second time. This package holds the file, a loader with one-line
errors, a fast codec compiled from it (``codec``), the E2E protection
(``e2e``), SecOC's protocol (``secoc``) and the lock-step's frames (``lockstep``).
What both nodes share but is not the matrix lives in two sub-packages: ``bus``
(options, opening, filters, frame I/O, faults, key files) above the matrix, and
``common`` (errors, units, TOML reading, CLI helpers, the rate keeper) below it.

A DBC a user hands over (``--dbc FILE``) is hostile until checked: the loader
reads at most ``MAX_DBC_BYTES`` of a regular file, and before cantools parses
it, refuses the few things cantools would spend memory and time on in
proportion to a number in the text (a frame of 999999999 bytes, a signal of
999999999 bits, an extended-multiplexing range of 2^32 values: cantools
builds a bit pattern or a list that long). What the rig's codec cannot use
is refused after parsing, by ``dbc.codec.Codec``.
"""

from __future__ import annotations

import io
import logging
import re
import stat
from pathlib import Path

from dbc.common.errors import OpenerError
from dbc.common.pycan import import_can

import_can()  # before any module of the rig imports python-can (dbc/common/pycan.py says why)

DBC_PATH = Path(__file__).with_name("opener.dbc")

# The shipped opener.dbc is 35 KiB (two thirds of it comments); 1 MiB is 30 times that and still a whole vehicle's
# matrix of ~3000 messages. cantools parses 1 MiB in ~6 s and ~90 MB on the rig's machine.
MAX_DBC_BYTES = 1 << 20
# Classic CAN carries at most 8 data bytes a frame; the rig does not run CAN FD.
CLASSIC_CAN_MAX_BYTES = 8
# A signal the codec packs into one integer of a classic frame: at most 64 bits, inside bits 0..63.
MAX_SIGNAL_BITS = 8 * CLASSIC_CAN_MAX_BYTES

# The pre-scan reads the text as cantools's DBC tokenizer does (cantools.database.can.formats.dbc.
# dbc_loader: its token rules), so no spelling gets a number past it: comments (//...) and strings
# first, in one left-to-right pass as the tokenizer meets them; then a message's and a signal's
# header with any whitespace (newlines too) between the tokens. Possessive quantifiers: linear.
_COMMENT_OR_STRING = re.compile(r'//.*?\n|"(?:\\"|[^"])*?"', re.DOTALL)
_W, _S = "[A-Za-z0-9_]", "[ \r\n\t]"
_BO = re.compile(rf"(?<!{_W})BO_{_S}++[+-]?\d++{_S}++({_W}++){_S}*+:{_S}*+([+-]?\d++)(?![.\deE])")
_SG = re.compile(rf"(?<!{_W})SG_{_S}++({_W}++){_S}*+(?:{_W}++{_S}*+)?:{_S}*+([+-]?\d++)(?![.\deE]){_S}*+\|{_S}*+"
                 rf"([+-]?\d++)(?![.\deE]){_S}*+@")
_SG_MUL_VAL = re.compile(rf"(?<!{_W})SG_MUL_VAL_{_S}++[+-]?\d")


class DbcError(OpenerError, ValueError):
    """A DBC file that cannot be used; the message is one line."""


def shown(text, n: int = 60) -> str:
    """A name or value from a DBC inside a one-line message: control characters escaped, cut at n."""
    s = repr(str(text))[1:-1]
    return s if len(s) <= n else s[:n] + "..."


def load_database(path: str | Path | None = None, strict: bool = True):
    """cantools database of the DBC (strict: overlapping or out-of-frame signals are errors)."""
    import cantools  # deferred: cantools costs ~0.4 s to import; only loading a DBC file needs it

    path = Path(path) if path is not None else DBC_PATH
    text = _read_text(path)
    _prescan(path, text)
    log = logging.getLogger("cantools")
    level = log.level
    log.setLevel(logging.ERROR)  # its warnings (e.g. a message name twice) would be a second line: Codec refuses those
    try:
        return cantools.database.load_string(text, database_format="dbc", strict=strict)
    except Exception as exc:  # cantools raises ParseError, Error, ValueError, ... on bad content
        cause = getattr(exc, "e_dbc", None) or exc
        msg = " ".join(str(exc).split())
        if msg in ("", 'DBC: ""'):
            msg = type(cause).__name__
        raise DbcError(f"{path}: malformed DBC ({shown(msg, 300)})") from None
    finally:
        log.setLevel(level)


def _read_text(path: Path) -> str:
    """The file's text as cantools's load_file reads it (cp1252, undecodable bytes replaced,
    universal newlines), from a regular file of at most MAX_DBC_BYTES."""
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise DbcError(f"{path}: not a regular file (a DBC file is read whole)")
        if st.st_size > MAX_DBC_BYTES:
            raise DbcError(f"{path}: {st.st_size} bytes, more than a DBC file may have ({MAX_DBC_BYTES} bytes)")
        with open(path, "rb") as f:
            raw = f.read(MAX_DBC_BYTES + 1)
    except FileNotFoundError:
        raise DbcError(f"{path}: no such DBC file") from None
    except OSError as exc:
        raise DbcError(f"{path}: cannot read DBC file ({exc.strerror or exc})") from None
    if len(raw) > MAX_DBC_BYTES:  # it grew after the stat
        raise DbcError(f"{path}: more than a DBC file may have ({MAX_DBC_BYTES} bytes)")
    return io.TextIOWrapper(io.BytesIO(raw), encoding="cp1252", errors="replace").read()


def _int(digits: str) -> int:
    """A length or bit number as written; past 18 digits only its sign matters (and int() refuses
    more than 4300 digits)."""
    body = digits.lstrip("+-")
    if len(body) > 18:
        return -(10**19) if digits.startswith("-") else 10**19
    return int(digits)


def _prescan(path: Path, text: str) -> None:
    """Refuse, before cantools sees them, the numbers cantools would allocate in proportion to:
    ``BO_ id name : LENGTH``, ``SG_ name [mux] : START|LENGTH@``, and any ``SG_MUL_VAL_`` entry
    (cantools expands its ranges into lists)."""
    text = _COMMENT_OR_STRING.sub(" ", text)
    if _SG_MUL_VAL.search(text):
        raise DbcError(f"{path}: extended multiplexing (SG_MUL_VAL_) is not supported: the rig's codec has "
                       "no multiplexed signals")
    for m in _BO.finditer(text):
        size = _int(m.group(2))
        if not 0 <= size <= CLASSIC_CAN_MAX_BYTES:
            raise DbcError(f"{path}: message {shown(m.group(1))} is {shown(m.group(2), 24)} bytes long: the rig runs classic CAN, "
                           f"0 to {CLASSIC_CAN_MAX_BYTES} bytes a frame (CAN FD is not supported)")
    for m in _SG.finditer(text):
        start, length = _int(m.group(2)), _int(m.group(3))
        if not 1 <= length <= MAX_SIGNAL_BITS:
            raise DbcError(f"{path}: signal {shown(m.group(1))} is {shown(m.group(3), 24)} bits long: a signal has 1 to "
                           f"{MAX_SIGNAL_BITS} bits in a classic CAN frame")
        if not 0 <= start < MAX_SIGNAL_BITS:
            raise DbcError(f"{path}: signal {shown(m.group(1))} starts at bit {shown(m.group(2), 24)}: outside a classic CAN frame "
                           f"(bits 0 to {MAX_SIGNAL_BITS - 1})")
