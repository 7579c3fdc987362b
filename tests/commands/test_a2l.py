"""`opener a2l`: the A2L of the ECU's XCP image, written where asked, never over a file by accident."""

from __future__ import annotations

import subprocess
import sys

from firmware_py.core.calibration import load_calibration
from firmware_py.xcp.image import Layout


def opener(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "a2l", *args], capture_output=True, text=True,
                          timeout=120, cwd=cwd)


def test_it_writes_the_identifier_named_file_and_never_overwrites_it_by_accident(tmp_path):
    epk = Layout(load_calibration()).epk
    p = opener(cwd=tmp_path)
    assert p.returncode == 0 and f"EPK {epk}" in p.stdout, p.stderr
    f = tmp_path / f"{epk}.a2l"
    text = f.read_text(encoding="ascii")
    assert text.startswith("ASAP2_VERSION 1 71") and f'EPK "{epk}"' in text
    f.write_text("mine")
    p = opener(cwd=tmp_path)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "exists" in p.stderr and f.read_text() == "mine"
    assert opener("--overwrite", cwd=tmp_path).returncode == 0 and f.read_text(encoding="ascii") == text
    out = opener("-o", "-")
    assert out.returncode == 0 and out.stdout == text


def test_bad_places_and_bad_calibrations_are_one_line(tmp_path):
    for args, why in ((["-o", str(tmp_path)], "is a directory"),
                      (["-o", str(tmp_path / "no" / "x.a2l")], "cannot write"),
                      (["--ecu-calibration", str(tmp_path / "missing.toml")], "missing.toml")):
        p = opener(*args)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and why in p.stderr and "Traceback" not in p.stderr, p.stderr
