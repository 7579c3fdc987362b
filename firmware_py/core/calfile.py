"""What every calibration file shares: the one error type, the .npz reader with JSON metadata, and
the checks of a table's numbers and keys.

The motor map (``motor_map``) and the switch predictor's weights
(``predictor``) are both .npz files with a ``meta`` array; both load through
here, so the predictor needs nothing of the calibration module and the
calibration can bundle the predictor.

An .npz is a zip of .npy members, and every size in it is the file's word:
the zip directory's member count and sizes, each member's compression ratio,
each .npy header's shape and dtype. ``read_npz`` checks all of them against
the caps below *before* it decompresses or allocates anything, so a forged
shape (1e12 elements), a zip bomb, a pickle or an object array is refused in
one line instead of exhausting memory or running code.
"""

from __future__ import annotations

import json
import math
import os
import stat
import struct
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.lib import format as npy

from dbc.common.errors import OpenerError
from dbc.common.tomlfile import brief, check_keys, check_tree, label, one_line

# The shipped files are 21 kB (motor_map.npz) and 44 kB (predictor.npz); the largest
# member is a 2.2 MB split table (85 x 41 x 5 x 4 x 4 float64).
MAX_NPZ_BYTES = 32 << 20         # the file: 1500x the larger shipped one
MAX_NPZ_MEMBERS = 2048           # arrays: predictor.npz has 91 (15 networks x 6 + meta)
MAX_MEMBER_BYTES = 32 << 20      # one array, uncompressed: 15x the shipped split table (4 M cells)
MAX_TOTAL_BYTES = 96 << 20       # all arrays together, uncompressed: 20x the shipped motor map
# Deflate itself cannot exceed ~1030:1, so a member claiming more has a forged size;
# the shipped split tables reach 282:1 (u_f takes 11 values). The size caps above are
# what bound an honest bomb: nothing is decompressed past a member's declared size.
MAX_COMPRESSION_RATIO = 1100
MAX_DIRECTORY_BYTES = 1 << 20    # the zip's central directory: 2048 members need < 400 kB
MAX_NDIM = 8                     # dimensions of one array: the split tables have 5
MAX_META_BYTES = 1 << 20         # the JSON metadata (stored as UTF-32): the shipped ones are 3.5 and 16 kB
MAX_META_DEPTH = 8               # its nesting: the shipped ones go 2 deep
_NUMERIC_KINDS = "iuf"           # signed, unsigned, float: what a table may hold ('U' for meta)
_EOCD = struct.Struct("<4s4H2LH")  # zip's end-of-central-directory record
_EOCD_SIG = b"PK\x05\x06"


class CalibrationError(OpenerError, ValueError):
    """An unusable calibration; the message is one line."""


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:30]} is beyond the range of a number")
    return value


def read_meta(arrays: dict[str, np.ndarray], src: str, fmt: str) -> dict[str, Any]:
    """The JSON metadata array of an .npz calibration file, checked to be of format ``fmt``."""
    if "meta" not in arrays:
        raise CalibrationError(f"{src}: missing array 'meta'")
    a = arrays["meta"]
    if not isinstance(a, np.ndarray) or a.dtype.kind != "U" or a.ndim != 0:
        raise CalibrationError(f"{src}: meta: not valid JSON (expected one text, got a {getattr(a, 'dtype', '?')} array)")
    try:
        meta = json.loads(str(a), parse_constant=_refuse_constant, parse_float=_finite_float)
    except RecursionError:
        raise CalibrationError(f"{src}: meta: not valid JSON (nested too deeply)") from None
    except (ValueError, TypeError) as exc:  # JSONDecodeError, NaN/Infinity, an integer of > 4300 digits
        raise CalibrationError(f"{src}: meta: not valid JSON ({one_line(exc)})") from None
    check_tree(meta, f"{src}: meta", CalibrationError, MAX_META_DEPTH)
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise CalibrationError(f"{src}: meta.format: expected '{fmt}'")
    return meta


def numeric(src: str, name: str, a: Any) -> np.ndarray:
    """``a`` if it is an array of numbers (int or float), else a one-line CalibrationError."""
    if not isinstance(a, np.ndarray) or a.dtype.kind not in _NUMERIC_KINDS or a.dtype.names is not None:
        raise CalibrationError(f"{src}: {name}: expected numbers, got {getattr(a, 'dtype', type(a).__name__)}")
    return a


def _directory_size(f: BinaryIO, size: int, src: str) -> None:
    """Refuse a zip whose end record announces more members or a larger directory than the caps,
    before ``zipfile`` reads that directory into memory (the same search zipfile makes)."""
    tail_len = min(size, _EOCD.size + 0xFFFF)
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    at = tail.rfind(_EOCD_SIG)
    if at < 0 or len(tail) - at < _EOCD.size:
        return  # not a zip: zipfile says so in its own words
    _sig, _disk, _cd_disk, _n_disk, n_total, cd_size, _cd_off, _clen = _EOCD.unpack(tail[at:at + _EOCD.size])
    if n_total == 0xFFFF or cd_size == 0xFFFFFFFF:
        raise CalibrationError(f"{src}: a zip64 archive: not an .npz this program writes")
    if n_total > MAX_NPZ_MEMBERS:
        raise CalibrationError(f"{src}: {n_total} arrays, at most {MAX_NPZ_MEMBERS}")
    if cd_size > MAX_DIRECTORY_BYTES:
        raise CalibrationError(f"{src}: zip directory of {cd_size} bytes, at most {MAX_DIRECTORY_BYTES}")


def _check_members(zf: zipfile.ZipFile, src: str) -> list[tuple[str, zipfile.ZipInfo]]:
    infos = zf.infolist()
    if len(infos) > MAX_NPZ_MEMBERS:
        raise CalibrationError(f"{src}: {len(infos)} arrays, at most {MAX_NPZ_MEMBERS}")
    out: list[tuple[str, zipfile.ZipInfo]] = []
    seen: set[str] = set()
    total = 0
    for info in infos:
        name = info.filename
        what = f"{src}: member {label(name)}"
        if not name.endswith(".npy") or info.is_dir():
            raise CalibrationError(f"{what}: not an .npy array")
        if name in seen:
            raise CalibrationError(f"{what}: appears twice")
        seen.add(name)
        if info.flag_bits & 0x1:
            raise CalibrationError(f"{what}: encrypted")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise CalibrationError(f"{what}: compression method {info.compress_type} (an .npz is stored or deflated)")
        if info.file_size > MAX_MEMBER_BYTES:
            raise CalibrationError(f"{what}: {info.file_size} bytes uncompressed, at most {MAX_MEMBER_BYTES}")
        if info.file_size > MAX_COMPRESSION_RATIO * max(info.compress_size, 1):
            raise CalibrationError(f"{what}: compressed {info.file_size // max(info.compress_size, 1)}:1, "
                                   f"at most {MAX_COMPRESSION_RATIO}:1 (a zip bomb)")
        total += info.file_size
        if total > MAX_TOTAL_BYTES:
            raise CalibrationError(f"{src}: more than {MAX_TOTAL_BYTES} bytes of arrays uncompressed")
        out.append((name[:-4], info))
    return out


def _check_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, what: str) -> None:
    """Read one member's .npy header and refuse what it declares, before any allocation."""
    with zf.open(info) as fp:
        version = npy.read_magic(fp)
        if version == (1, 0):
            shape, _fortran, dtype = npy.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, _fortran, dtype = npy.read_array_header_2_0(fp)
        else:
            raise CalibrationError(f"{what}: .npy format version {version[0]}.{version[1]} (1.0 or 2.0 expected)")
        offset = fp.tell()
    if dtype.hasobject or dtype.names is not None or dtype.shape != ():
        raise CalibrationError(f"{what}: dtype {dtype} (objects, pickles and records are not read)")
    if dtype.kind not in _NUMERIC_KINDS + "U" or (dtype.kind != "U" and dtype.itemsize > 8):
        raise CalibrationError(f"{what}: dtype {dtype} (numbers or text expected)")
    if len(shape) > MAX_NDIM:
        raise CalibrationError(f"{what}: {len(shape)} dimensions, at most {MAX_NDIM}")
    count = math.prod(shape)   # Python ints: no overflow, whatever the header claims
    nbytes = count * dtype.itemsize
    if nbytes > MAX_MEMBER_BYTES or (dtype.kind == "U" and nbytes > MAX_META_BYTES):
        raise CalibrationError(f"{what}: shape {shape} of {dtype} is {nbytes} bytes, "
                               f"at most {MAX_META_BYTES if dtype.kind == 'U' else MAX_MEMBER_BYTES}")
    if offset + nbytes != info.file_size:
        raise CalibrationError(f"{what}: header declares {nbytes} bytes of data, the member holds "
                               f"{info.file_size - offset}")


def read_npz(path: Path, what: str, file_kind: str = "calibration file") -> dict[str, np.ndarray]:
    """Every array of an .npz calibration file (no pickles, every size checked first);
    CalibrationError in one line."""
    src = str(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read {file_kind} ({exc.strerror or one_line(exc)})") from None
    if not stat.S_ISREG(st.st_mode):
        raise CalibrationError(f"{path}: cannot read {file_kind} (not a regular file)")
    if st.st_size > MAX_NPZ_BYTES:
        raise CalibrationError(f"{path}: {file_kind} of {st.st_size} bytes, at most {MAX_NPZ_BYTES}")
    try:
        with open(path, "rb") as f:
            _directory_size(f, st.st_size, src)
            f.seek(0)
            with zipfile.ZipFile(f) as zf:
                members = _check_members(zf, src)
                for _key, info in members:
                    _check_header(zf, info, f"{src}: member {label(info.filename)}")
                out = {}
                for key, info in members:
                    with zf.open(info) as fp:
                        out[key] = npy.read_array(fp, allow_pickle=False)
                return out
    except CalibrationError:
        raise
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read {file_kind} ({exc.strerror or one_line(exc)})") from None
    except (ValueError, zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, NotImplementedError,
            RuntimeError, struct.error) as exc:  # a corrupt zip, deflate stream or .npy header
        raise CalibrationError(f"{path}: not a readable {what} (.npz): {one_line(exc)}") from None


# -- checks of a calibration table's values (ecu.toml's tables, the motor map's envelope) --
def number(src: str, where: str, table: dict[str, Any], key: str, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False) -> float:
    """``table[key]`` as a finite float within [lo, hi] (lo excluded with ``lo_open``), or one line naming it."""
    if key not in table:
        raise CalibrationError(f"{src}: missing key {where}.{key}")
    v = table[key]
    try:
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(float(v))
    except OverflowError:  # an integer beyond the float range (a table not read through dbc.common.tomlfile)
        ok = False
    if not ok:
        raise CalibrationError(f"{src}: {where}.{key}: expected a finite number, got {brief(v)}")
    v = float(v)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise CalibrationError(f"{src}: {where}.{key}: must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise CalibrationError(f"{src}: {where}.{key}: must be <= {hi:g}, got {v:g}")
    return v


def allowed_keys(src: str, where: str, table: dict[str, Any], allowed: Iterable[str]) -> None:
    """A key not in ``allowed``: one line naming it and the allowed ones (a typo is never ignored)."""
    check_keys(table, allowed, where, CalibrationError, src)
