"""Every script under scripts/ answers --help: it imports (a module that moved breaks it here,
not in a user's hands) and it runs nothing. scripts/validate_plant.py had been unable to
import since the bench split into offline/ and studies/, and no test ran it."""

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = sorted((Path(__file__).resolve().parents[2] / "scripts").glob("*.py"))


def test_there_are_scripts():
    assert len(SCRIPTS) > 20


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_a_script_answers_help_and_runs_nothing(script, tmp_path):
    p = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120,
                       cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "usage:" in p.stdout and "Traceback" not in p.stderr
    assert list(tmp_path.iterdir()) == []
