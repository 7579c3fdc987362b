"""python-can, imported without asammdf: every process of the rig imports python-can through here.

python-can's ``can.io.mf4`` imports asammdf at ``import can`` wherever asammdf is
installed (the ``mf4`` extra, and the test extra), and asammdf imports pandas: a fresh
interpreter's ``import can`` took 2.2-3.1 s instead of 0.55-0.67 s on the 2-core
development machine, and a run of the rig starts up to three interpreters. No process of
the rig reads or writes MF4; ``opener export OUT.mf4`` does, and loads it then
(``mf4_module``). ``dbc``, ``firmware_py`` and ``vehicle_sim`` call ``import_can`` from
their ``__init__``, before any of their modules imports ``can``.

``import_can`` does not import python-can itself: it puts a finder first on
``sys.meta_path`` that hides asammdf while python-can's own modules run, whoever imports
``can`` first. The commands that never touch a bus (``opener simulate``, ``study``,
``cycles``) so skip python-can's 0.6 s; the finder removes itself at that first import.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
from types import ModuleType


class _HideAsammdf(importlib.abc.Loader):
    """python-can's own loader, run with ``import asammdf`` raising ImportError."""

    def __init__(self, loader) -> None:
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        hid = "asammdf" not in sys.modules
        if hid:
            sys.modules["asammdf"] = None  # type: ignore[assignment]
        try:
            self.loader.exec_module(module)
        finally:
            if hid and sys.modules.get("asammdf", 0) is None:
                del sys.modules["asammdf"]

    def __getattr__(self, name: str):  # resources, get_filename, is_package: the real loader's
        return getattr(self.loader, name)


class _CanFinder(importlib.abc.MetaPathFinder):
    """Finds ``can`` as the path finder does, with its loader wrapped; once."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != "can":
            return None
        _remove_finder()
        if "asammdf" in sys.modules:
            return None  # MF4 was wanted first: python-can may use it
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _HideAsammdf(spec.loader)
        return spec


_FINDER = _CanFinder()


def _remove_finder() -> None:
    if _FINDER in sys.meta_path:
        sys.meta_path.remove(_FINDER)


def import_can() -> None:
    """Make the first ``import can`` hide asammdf from python-can, unless either is imported already."""
    if "can" in sys.modules or "asammdf" in sys.modules or _FINDER in sys.meta_path:
        return
    sys.meta_path.insert(0, _FINDER)


def mf4_module() -> ModuleType:
    """python-can's ``can.io.mf4`` with asammdf loaded; ImportError where asammdf is not installed."""
    import asammdf  # noqa: F401
    import can.io.mf4 as mf4

    if mf4.asammdf is None:  # imported while asammdf was hidden (import_can): again, now with it
        mf4 = importlib.reload(mf4)
    return mf4
