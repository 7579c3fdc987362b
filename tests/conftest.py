import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def params():
    from vehicle_sim.plant.parameters import load_params

    return load_params()


def run_cli(*args: str, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """Run ``opener`` as a user would (a fresh interpreter), capturing output."""
    return subprocess.run([sys.executable, "-m", "vehicle_sim.commands", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, **kw)


def assert_one_line_error(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    assert proc.returncode != 0, proc.stdout
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(err.splitlines()) == 1, err
    for f in fragments:
        assert f in err, err
