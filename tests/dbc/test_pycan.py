"""python-can without asammdf in the rig's processes (dbc/common/pycan.py), MF4 still where it is asked for."""

from __future__ import annotations

import subprocess
import sys

import pytest


def _fresh(code: str) -> str:
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip()


@pytest.mark.parametrize("package", ["dbc", "firmware_py", "vehicle_sim"])
def test_the_rigs_processes_import_python_can_without_asammdf(package):
    pytest.importorskip("asammdf")  # installed (the test extra has it): python-can would import it and pandas
    got = _fresh(f"import sys, {package}, can, can.io; print('asammdf' in sys.modules, 'pandas' in sys.modules)")
    assert got == "False False"


def test_mf4_is_loaded_where_it_is_asked_for():
    pytest.importorskip("asammdf")
    got = _fresh("import sys, firmware_py\nfrom dbc.common.pycan import mf4_module\n"
                 "m = mf4_module()\nprint(m.asammdf is not None, 'asammdf' in sys.modules)")
    assert got == "True True"


def test_the_packages_do_not_import_python_can_until_it_is_used():
    """import_can only arranges how python-can loads (a run without a bus skips its
    0.6 s); python-can loaded later still leaves asammdf out, and with its own loader's files."""
    got = _fresh("import sys, dbc, firmware_py, vehicle_sim\nprint('can' in sys.modules)\n"
                 "import can\nfrom can.io import mf4\n"
                 "print('asammdf' in sys.modules, mf4.asammdf, can.Message(arbitration_id=1).arbitration_id)\n"
                 "import dbc.common.pycan\nprint(dbc.common.pycan._FINDER in sys.meta_path)")
    assert got.splitlines() == ["False", "False None 1", "False"]
