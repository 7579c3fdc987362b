"""Fixtures every test may use: where the repository is, the golden log, the plant's
parameters, and three ways to look at the ``opener`` command line.

- ``opener(*args)`` runs a command in this process (``vehicle_sim.commands.main``) and
  captures what it prints: the fast way, for everything that is not about processes.
- ``opener_process(*args)`` runs it as a user would, a fresh interpreter
  (``python -m vehicle_sim.commands``); for signals, kills and programs as programs.
- ``one_line_error(result, *fragments)``: the project's error convention - a non-zero
  exit, one line on stderr naming the fragments, never a traceback.

Both runners return a ``subprocess.CompletedProcess`` (``returncode``, ``stdout``, ``stderr``).
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def root() -> Path:
    """The repository's root (the parent of tests/)."""
    return _ROOT


@pytest.fixture(scope="session")
def golden(root) -> Path:
    """The golden lock-step log (scripts/make_golden_log.py) that replay must reproduce."""
    return root / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap"


@pytest.fixture(scope="session")
def params():
    from vehicle_sim.plant.parameters import load_params

    return load_params()


def _exit_status(code) -> tuple[int, str]:
    """What the interpreter makes of ``SystemExit(code)``: the status, and what it prints."""
    if code is None:
        return 0, ""
    if isinstance(code, int):
        return code, ""
    return 1, f"{code}\n"


# The interpreter's own warning filters (no -W, no PYTHONWARNINGS): what a fresh
# ``opener`` would show on its stderr.
_DEFAULT_WARNING_FILTERS = (
    ("default", DeprecationWarning, "__main__"),
    ("ignore", DeprecationWarning, ""),
    ("ignore", PendingDeprecationWarning, ""),
    ("ignore", ImportWarning, ""),
    ("ignore", ResourceWarning, ""),
)


class CommandTimeout(BaseException):
    """An in-process command ran past its timeout (a BaseException: no ``except OSError``
    or ``except Exception`` in the command may take it for its own failure)."""


def _on_alarm(signum, frame):
    raise CommandTimeout("the in-process opener command did not end in time")


def run_in_process(args, root: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """``opener ARGS`` through ``vehicle_sim.commands.main`` in this process.

    What a fresh interpreter would give the command it gets here too, and what the
    command changes is put back: it runs in the repository's root (as the subprocess
    did), with ``sys.argv`` ``["opener", *args]``; its stdout and stderr are captured, and
    so are the warnings and log records a fresh interpreter would print on stderr;
    argparse's ``SystemExit`` becomes the return code. Afterwards the SIGINT/SIGTERM
    handlers that ``run``, ``record``, ``track``, ``ecu`` and ``sim`` install, the working
    directory, the environment and ``sys.argv`` are restored. An exception that escapes
    ``main`` (a bug: a fresh interpreter would print its traceback) fails the test.
    ``timeout`` (SIGALRM) ends a command that hangs with ``CommandTimeout``."""
    from vehicle_sim.commands import main

    args = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    saved_signals = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM)}
    saved_cwd, saved_env, saved_argv = os.getcwd(), dict(os.environ), sys.argv
    log_handler = logging.StreamHandler(err)   # as logging's last resort: WARNING and up, the bare message
    log_handler.setLevel(logging.WARNING)
    logging.getLogger().addHandler(log_handler)
    try:
        os.chdir(root)
        sys.argv = ["opener", *args]
        signal.signal(signal.SIGALRM, _on_alarm)
        signal.setitimer(signal.ITIMER_REAL, timeout)
        with warnings.catch_warnings(record=True) as caught, \
                contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            warnings.resetwarnings()
            for action, category, module in _DEFAULT_WARNING_FILTERS:
                warnings.filterwarnings(action, category=category, module=module, append=True)
            try:
                code, said = main(args), ""
            except SystemExit as exc:
                code, said = _exit_status(exc.code)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
        err.write(said)
        for w in caught:
            err.write(warnings.formatwarning(w.message, w.category, w.filename, w.lineno, w.line))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        logging.getLogger().removeHandler(log_handler)
        for s, handler in saved_signals.items():
            if handler is not None:  # None: a handler not installed from Python, left alone
                signal.signal(s, handler)
        os.chdir(saved_cwd)
        sys.argv = saved_argv
        if dict(os.environ) != saved_env:
            os.environ.clear()
            os.environ.update(saved_env)
    return subprocess.CompletedProcess(["opener", *args], int(code), out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def opener(root):
    """``opener(*args, timeout=300)``: an ``opener`` command run in this process."""
    def run(*args, timeout: float = 300) -> subprocess.CompletedProcess:
        return run_in_process(args, root, timeout)

    return run


@pytest.fixture(scope="session")
def opener_in():
    """``opener_in(cwd, *args, timeout=300)``: like ``opener``, run in the folder ``cwd``
    (for commands whose defaults write beside them)."""
    def run(cwd, *args, timeout: float = 300) -> subprocess.CompletedProcess:
        return run_in_process(args, Path(cwd), timeout)

    return run


@pytest.fixture(scope="session")
def opener_process(root):
    """``opener_process(*args, timeout=300, console_script=False, **kw)``: an ``opener``
    command run as a user would, a fresh interpreter (``python -m vehicle_sim.commands``,
    or the installed ``opener`` script with ``console_script``), output captured; ``kw``
    go to ``subprocess.run``."""
    def run(*args, timeout: float = 300, console_script: bool = False, **kw) -> subprocess.CompletedProcess:
        if console_script:
            script = shutil.which("opener", path=str(Path(sys.executable).parent)) or shutil.which("opener")
            if script is None:
                pytest.skip("the opener console script is not installed (pip install -e .)")
            cmd = [script]
        else:
            cmd = [sys.executable, "-m", "vehicle_sim.commands"]
        return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=root, **kw)

    return run


def _assert_one_line_error(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    assert proc.returncode != 0, proc.stdout
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(err.splitlines()) == 1, err
    for f in fragments:
        assert f in err, err


@pytest.fixture(scope="session")
def one_line_error():
    """``one_line_error(result, *fragments)``: a non-zero exit, one line on stderr that
    contains every fragment, no traceback."""
    return _assert_one_line_error


# -- the quick loop: ``pytest -m "not rig"`` ------------------------------------------------
# A test is "rig" when it starts a process, a rig or a whole drive: everything in tests/bench,
# tests/commands and tests/validation (rigs, command lines, studies), and elsewhere every test
# that uses a fixture which starts a process, or is marked slow or vcan. What is left is the
# pure code of the ECU, the plant and the matrix, tested in this process.
_RIG_FOLDERS = ("bench", "commands", "validation")
_PROCESS_FIXTURES = {"opener_process", "bomb_runs"}   # fixtures that start processes
_STARTS_PROCESS = ("subprocess.", "Popen(", "multiprocessing", "unshare", "sys.executable")


def _starts_process(item) -> bool:
    import inspect

    fn = getattr(item, "function", None)
    try:
        src = inspect.getsource(fn) if fn is not None else ""
    except (OSError, TypeError):
        return False
    return any(s in src for s in _STARTS_PROCESS)


# -- what runs alone: ``pytest -m serial`` -------------------------------------------------------
# The suite runs on two workers (``-n 2 --dist loadfile -m "not serial"``), then these files one
# test at a time (``-m serial``): real-time loops, XCP masters on a live ECU, live-view servers, SIGSTOP
# and SIGKILL of a rig. What they assert about time and ordering is about the rig; beside a second
# job's processes on a two-core machine it was about the neighbour (four fresh-clone runs on two
# workers failed four different ones of them, each passing alone).
_SERIAL_FILES = {
    "bench/test_babbling.py", "bench/test_live.py", "bench/test_live_hostile.py", "bench/test_lossless.py",
    "bench/test_log_safety.py", "bench/test_log_time.py", "bench/test_rig.py", "bench/test_secoc_copies.py",
    "bench/test_secoc_restart.py", "bench/test_xcp_attacks_rig.py", "bench/test_xcp_flood.py",
    "bench/test_xcp_rig.py", "commands/test_run_exits.py", "firmware/test_rt_drain.py", "firmware/test_xcp.py",
    "firmware/test_xcp_fd.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        parts = Path(str(item.fspath)).relative_to(_ROOT / "tests").parts
        if "/".join(parts) in _SERIAL_FILES or ("real time" in item.nodeid and parts[-1] == "test_fault_matrix.py"):
            item.add_marker(pytest.mark.serial)   # the fault matrix's real-time scenarios, too
        if (parts[0] in _RIG_FOLDERS or _PROCESS_FIXTURES & set(getattr(item, "fixturenames", ()))
                or item.get_closest_marker("slow") or item.get_closest_marker("vcan") or _starts_process(item)):
            item.add_marker(pytest.mark.rig)
