"""What every calibration file shares: the one error type, and the .npz reader with JSON metadata.

The split tables (``calibration``) and the switch predictor's weights
(``predictor``) are both .npz files with a ``meta`` array; both load through
here, so the predictor needs nothing of the calibration module and the
calibration can bundle the predictor.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from dbc.errors import OpenerError


class CalibrationError(OpenerError, ValueError):
    """An unusable calibration; the message is one line."""


def read_meta(arrays: dict[str, np.ndarray], src: str, fmt: str) -> dict[str, Any]:
    """The JSON metadata array of an .npz calibration file, checked to be of format ``fmt``."""
    if "meta" not in arrays:
        raise CalibrationError(f"{src}: missing array 'meta'")
    try:
        meta = json.loads(str(arrays["meta"]))
    except (ValueError, TypeError) as exc:
        raise CalibrationError(f"{src}: meta: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise CalibrationError(f"{src}: meta.format: expected '{fmt}'")
    return meta


def read_npz(path: Path, what: str, file_kind: str = "calibration file") -> dict[str, np.ndarray]:
    """Every array of an .npz calibration file (no pickles); CalibrationError in one line."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise CalibrationError(f"{path}: cannot read {file_kind} (No such file or directory)") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise CalibrationError(f"{path}: not a readable {what} (.npz): {exc}") from None
