"""python-can, imported without asammdf: every process of the rig imports python-can through here.

python-can's ``can.io.mf4`` imports asammdf at ``import can`` wherever asammdf is
installed (the ``mf4`` extra, and the test extra), and asammdf imports pandas: a fresh
interpreter's ``import can`` took 2.2-3.1 s instead of 0.55-0.67 s on the 2-core
development machine, and a run of the rig starts up to three interpreters. No process of
the rig reads or writes MF4; ``opener export OUT.mf4`` does, and loads it then
(``mf4_module``). ``dbc``, ``firmware_py`` and ``vehicle_sim`` call ``import_can`` from
their ``__init__``, before any of their modules imports ``can``.
"""

from __future__ import annotations

import importlib
import sys
from types import ModuleType


def import_can() -> None:
    """Import python-can with asammdf hidden from it, unless either is imported already."""
    if "can" in sys.modules or "asammdf" in sys.modules:
        return
    sys.modules["asammdf"] = None  # type: ignore[assignment]  # `import asammdf` raises ImportError there
    try:
        import can  # noqa: F401
    finally:
        del sys.modules["asammdf"]


def mf4_module() -> ModuleType:
    """python-can's ``can.io.mf4`` with asammdf loaded; ImportError where asammdf is not installed."""
    import asammdf  # noqa: F401
    import can.io.mf4 as mf4

    if mf4.asammdf is None:  # imported while asammdf was hidden (import_can): again, now with it
        mf4 = importlib.reload(mf4)
    return mf4
