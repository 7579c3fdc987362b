"""The main job needs only the bus: what the BM5 reference, the live view, the progress bar or
the figures need (/dev/shm, a free port, a terminal, a writable cache directory) is optional -
without it a command goes on and says in one line what it skipped, or refuses in one line
before it starts (docs/robustness.md, start-up dependencies)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.netns import NETNS, NETNS_WHY, netns_ok

# Inside ``unshare -m``: a read-only empty tmpfs over /dev/shm, as in a minimal container where
# it is not mounted (POSIX semaphores and shared memory cannot be made), then the command.
HIDE_SHM = "mount -t tmpfs -o ro,size=1k tmpfs /dev/shm"
NO_SHM = HIDE_SHM + " && exec \"$@\""


def _can_hide_shm() -> bool:
    if not sys.platform.startswith("linux") or os.geteuid() != 0 or not shutil.which("unshare"):
        return False
    return subprocess.run(["unshare", "-m", "sh", "-c", NO_SHM, "sh", "true"], capture_output=True).returncode == 0


needs_no_shm = pytest.mark.skipif(not _can_hide_shm(), reason="needs root and unshare -m to hide /dev/shm")


def _bare_env(tmp_path: Path) -> dict[str, str]:
    """No usable home or matplotlib cache (as root, mode bits stop nothing: paths under /proc cannot
    be made), no terminal's size."""
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES", "TERM")}
    env.update(HOME="/proc/no-home", MPLCONFIGDIR="/proc/no-mpl", XDG_CACHE_HOME="/proc/no-cache",
               OPENER_LOG_DIR=str(tmp_path / "logs"))
    return env


def _run(prefix: list[str], args: list[str], root: Path, tmp_path: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    # start_new_session: no controlling terminal either; stdin is /dev/null.
    return subprocess.run([*prefix, sys.executable, "-m", "vehicle_sim.commands", *args], cwd=root,
                          env=_bare_env(tmp_path), stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=timeout, start_new_session=True)


def test_shm_really_is_gone_in_the_namespace(root: Path, tmp_path: Path) -> None:
    if not _can_hide_shm():
        pytest.skip("needs root and unshare -m to hide /dev/shm")
    p = subprocess.run(["unshare", "-m", "sh", "-c", NO_SHM, "sh", sys.executable, "-c",
                        "import multiprocessing; multiprocessing.Lock()"], capture_output=True, text=True)
    assert p.returncode != 0 and "OSError" in p.stderr  # what the old reference pool died of


@needs_no_shm
@pytest.mark.slow
def test_run_without_shm_home_or_terminal_runs_to_the_end_with_its_reference(root: Path, tmp_path: Path) -> None:
    p = _run(["unshare", "-m", "sh", "-c", NO_SHM, "sh"],
             ["run", "--cycle", "nedc", "--duration", "14", "--embedded", "--json"], root, tmp_path)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr and p.stderr.strip() == "", p.stderr
    rep = json.loads(p.stdout.strip().splitlines()[-1])
    assert isinstance(rep["dsoc_imp_pct"], float) and rep["reference_dsoc_pct"] > 0  # no pool needed for it


@needs_no_shm
@pytest.mark.skipif(not netns_ok(), reason=NETNS_WHY)
@pytest.mark.slow
def test_two_process_run_without_shm(root: Path, tmp_path: Path) -> None:
    p = _run(["unshare", "-m", "-n", "sh", "-c", f"{HIDE_SHM} && {NETNS}", "sh"],
             ["run", "--cycle", "nedc", "--duration", "14", "-i", "udp_multicast", "-c", "239.74.163.34",
              "--no-progress"], root, tmp_path)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    assert "ΔSOC_imp vs BM5 (50:50)    " in p.stdout and "two processes" in p.stdout


@needs_no_shm
@pytest.mark.slow
def test_study_without_shm_runs_its_runs_in_turn_and_says_so(root: Path, tmp_path: Path) -> None:
    out = tmp_path / "study"
    p = _run(["unshare", "-m", "sh", "-c", NO_SHM, "sh"],
             ["study", "--cycles", "nedc", "--strategies", "BM13", "--duration", "20", "--jobs", "2",
              "--no-figures", "--out", str(out)], root, tmp_path)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    said = [ln for ln in p.stderr.splitlines() if "no process pool" in ln]
    assert len(said) == 1 and "/dev/shm" in said[0], p.stderr
    assert (out / "results.csv").is_file()


def test_a_taken_live_port_is_refused_in_one_line_before_anything_starts(opener, one_line_error, tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        log = tmp_path / "l.mcap"
        p = opener("run", "--cycle", "nedc", "--duration", "3", "--embedded", "--no-progress", "--no-reference",
                   "--live", f"127.0.0.1:{port}", "--log", log)
    assert p.returncode == 2, p.stdout + p.stderr
    one_line_error(p, str(port))
    assert not log.exists()


def test_a_home_that_cannot_be_written_costs_one_line_not_matplotlibs_warning(root: Path, tmp_path: Path) -> None:
    # a plotting command with no writable home (nor MPLCONFIGDIR): one line of ours, the figures all the same
    env = {k: v for k, v in os.environ.items() if k not in ("MPLCONFIGDIR", "XDG_CONFIG_HOME", "XDG_CACHE_HOME")}
    env["HOME"] = "/proc/no-home"
    out = tmp_path / "an"
    p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "analyze", str(root / "tests/golden/nedc_30s_bm13_lockstep.mcap"),
                        "--out", str(out), "--no-progress"], capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert lines == ["opener analyze: matplotlib's folder '/proc/no-home/.config/matplotlib' cannot be written: "
                     "using a temporary one for this run"], p.stderr
    assert any(f.suffix == ".png" for f in out.rglob("*"))
