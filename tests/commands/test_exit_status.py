"""Exit status 2 for every class of refused input, through the one error family.

The cases are those of ``scripts/crafted_inputs.py`` (hostile cycle CSVs, TOML
files of every kind, DBCs, ``.npz`` files, MCAP logs, fault specs and numeric
options). The script runs all of them as a user would, each in a fresh
interpreter under a memory and a time cap, and prints "N of M handled cleanly";
here every class runs in this process through ``vehicle_sim.commands.main``
(the refusal is the same code path, and fast), without the few inputs of tens
of MB or GB (``big=False``: those the script keeps).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _crafted():
    spec = importlib.util.spec_from_file_location("crafted_inputs", ROOT / "scripts" / "crafted_inputs.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


CRAFTED = _crafted()
MAKERS = (CRAFTED.cycle_cases, CRAFTED.toml_cases, CRAFTED.dbc_cases, CRAFTED.npz_cases, CRAFTED.mcap_cases,
          CRAFTED.key_cases, CRAFTED.spec_cases)
CLASSES = ("cycle CSV", "params TOML", "ECU calibration TOML", "scenario TOML", "course TOML", "DBC", "DBC (analyze)",
           "motor map .npz", "predictor .npz", "MCAP log (replay)", "MCAP log (analyze)",
           "MCAP log (export)", "key file", "fault spec", "numeric option")


def _small(case) -> bool:
    return not any(a.startswith("/dev/") for a in case.argv)  # /dev/zero: endless, the script's


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    d = tmp_path_factory.mktemp("crafted")
    out = []
    for make in MAKERS:
        out += make(d, big=False)
    (d / "cwd").mkdir()
    return d, out


def test_the_script_covers_every_class_and_150_inputs(cases):
    _, all_cases = cases
    assert len(all_cases) >= 150
    assert sorted({c.cls for c in all_cases}) == sorted(CLASSES)


@pytest.mark.parametrize("cls", CLASSES)
def test_every_refused_input_of_the_class_exits_2_with_one_line(cls, cases, opener_in):
    d, all_cases = cases
    mine = [c for c in all_cases if c.cls == cls and c.expect == "refused" and _small(c)]
    assert mine, cls
    bad = []
    for c in mine:
        before = set(os.listdir(d / "cwd"))
        p = opener_in(d / "cwd", *c.argv, timeout=120)
        lines = [x for x in p.stderr.splitlines() if x.strip()]
        escaped = [str(x) for x in c.must_not_exist if x.exists()]
        if p.returncode != 2 or len(lines) != 1 or "Traceback" in p.stderr or escaped:
            bad.append(f"{c.name}: exit {p.returncode}, {len(lines)} lines: {' | '.join(lines[:2])[:200]} {escaped}")
        assert set(os.listdir(d / "cwd")) == before, f"{c.name} wrote into its working folder"
    assert not bad, "\n".join(bad)
