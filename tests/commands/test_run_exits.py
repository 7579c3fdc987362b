"""``opener run`` exits that tell the truth: every process the rig starts dies with it (SIGKILL
of the command included), a run whose ECU did not drive exits 1 with one line, and a report on
too little driving says so instead of printing nan or 698 kWh/100 km."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.netns import NETNS, NETNS_WHY, netns_ok

needs_netns = pytest.mark.skipif(not sys.platform.startswith("linux") or not netns_ok(), reason=NETNS_WHY)


def _procs() -> dict[int, tuple[int, str, str]]:
    """pid -> (parent pid, state, command line) of every process /proc shows."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                after = fh.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmd = fh.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        out[int(d)] = (int(after[1]), after[0], cmd)
    return out


def _kind(cmd: str) -> str:
    if "-m firmware_py" in cmd:
        return "ecu"
    if "vehicle_sim.bench.rig.attacker" in cmd:
        return "attacker"
    if "_reference_main" in cmd:
        return "reference"
    if "-m vehicle_sim " in cmd:
        return "plant"
    return cmd[:60]


def _alive(pid: int) -> bool:
    got = _procs().get(pid)
    return got is not None and got[1] not in ("Z", "X")  # a zombie is dead, waiting for init to reap it


@needs_netns
@pytest.mark.slow
@pytest.mark.parametrize("mode, extra, kinds", [
    ("lockstep", [], {"ecu", "plant", "reference"}),
    ("realtime", [], {"ecu", "plant", "reference"}),
    ("lockstep", ["--fault", "spoof:EM_TorqueCmd@1-1000"], {"ecu", "plant", "reference", "attacker"}),
], ids=["lockstep", "realtime", "attacker"])
def test_no_child_outlives_a_sigkilled_run(tmp_path: Path, root: Path, mode: str, extra: list[str],
                                           kinds: set[str]) -> None:
    channel = "239.74.163.31"
    log = tmp_path / "k.mcap"
    rig = subprocess.Popen(["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, "-m", "vehicle_sim.commands",
                            "run", "--cycle", "nedc", "--mode", mode, "--no-progress",
                            "-i", "udp_multicast", "-c", channel, "--log", str(log), *extra],
                           cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen: dict[int, str] = {}
    try:  # the whole cycle: lock-step drives 60 s of it in 4 s here, and it must still run when killed
        # Until every kind of child is up and the run has driven a moment (ECU stepping).
        t_end = time.monotonic() + 30
        driving_since = None
        while time.monotonic() < t_end and rig.poll() is None:
            for pid, (ppid, _, cmd) in _procs().items():
                if ppid == rig.pid:
                    seen[pid] = _kind(cmd)   # again each time: a child caught between fork and exec shows the rig's command line
            if kinds <= set(seen.values()):
                driving_since = driving_since or time.monotonic()
                if time.monotonic() - driving_since > 1.5:
                    break
            time.sleep(0.05)
        assert rig.poll() is None, rig.stderr.read().decode()
        assert kinds <= set(seen.values()), seen
        rig.kill()
        rig.wait()
        time.sleep(1.0)
        left = {pid: kind for pid, kind in seen.items() if _alive(pid)}
        # ... and nothing else of this run (a grandchild) carries its bus or its log on its command line.
        left.update({pid: cmd[:80] for pid, (_, st, cmd) in _procs().items()
                     if st not in "ZX" and (channel in cmd or str(log) in cmd) and pid != os.getpid()})
        assert not left, f"alive 1 s after SIGKILL of the rig: {left}"
    finally:
        if rig.poll() is None:
            rig.kill()
            rig.wait()
        for pid in seen:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def _one_line(err: str, *fragments: str) -> str:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("opener run: error:")]
    assert len(lines) == 1, err
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


@pytest.mark.slow
def test_an_ecu_that_never_answers_the_handshake_exits_1_in_one_line(opener, tmp_path: Path) -> None:
    # Real time: the plant drives on its own clock whatever the ECU does; an ECU that sends
    # nothing (silenced from the start) never sets up the SecOC session, and the run drove nothing.
    p = opener("run", "--cycle", "nedc", "--duration", "3", "--mode", "realtime", "--embedded", "--no-progress",
               "--no-reference", "--log", tmp_path / "s.mcap", "--fault", "silence:ecu@0")
    assert p.returncode == 1, p.stdout + p.stderr
    _one_line(p.stderr, "never set up its SecOC session")
    assert "nan" not in p.stdout


@needs_netns
@pytest.mark.slow
def test_an_ecu_that_dies_mid_run_exits_1_in_one_line(root: Path, tmp_path: Path) -> None:
    # Real time: the plant drives on (traction off) after the ECU's death; the run is no result.
    p = subprocess.run(["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, "-m", "vehicle_sim.commands",
                        "run", "--cycle", "nedc", "--duration", "4", "--mode", "realtime", "--no-progress",
                        "--no-reference", "-i", "udp_multicast", "-c", "239.74.163.32", "--log",
                        str(tmp_path / "d.mcap"), "--fault", "kill:ecu@1"],
                       cwd=root, capture_output=True, text=True, timeout=60)
    assert p.returncode == 1, p.stdout + p.stderr
    _one_line(p.stderr, "the ECU process died (signal 9)")


@pytest.mark.slow
def test_a_run_too_short_to_say_says_so(opener, tmp_path: Path) -> None:
    # 5 s of NEDC is its idle start: 0.00 km driven.
    p = opener("run", "--cycle", "nedc", "--duration", "5", "--embedded", "--no-progress", "--log", tmp_path / "t.mcap")
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stdout.splitlines() if "energy from battery" in ln)
    assert "too short to say" in line and "kWh/100 km over" not in line, line
    assert "nan" not in p.stdout


def test_per_time_and_per_distance_figures_have_a_minimum() -> None:
    import numpy as np

    from vehicle_sim.loop.metrics import MIN_DURATION_S, switch_metrics

    t = np.arange(0, 0.5, 0.01)
    u = np.where(t > 0.2, 0.5, 0.0)
    assert switch_metrics(t, u, 0.5)["switches_per_s"] is None  # 1 switch in 0.5 s is not "2 /s"
    assert switch_metrics(t, u, MIN_DURATION_S)["switches_per_s"] == pytest.approx(1.0)


@needs_netns
def test_the_ecus_end_line_never_says_nan(root: Path) -> None:
    # A lock-step ECU alone, no plant: it never steps and ends by its idle timeout.
    p = subprocess.run(["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, "-m", "firmware_py",
                        "-i", "udp_multicast", "-c", "239.74.163.33", "--idle-timeout", "0.3"],
                       cwd=root, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    end = p.stderr.strip().splitlines()[-1]
    assert end.startswith("ecu: 0 steps (idle timeout)") and "nan" not in end, end


def test_the_real_time_end_line_without_steps() -> None:
    from firmware_py.__main__ import _timing_text
    from firmware_py.runtime import RunSummary

    text = _timing_text(RunSummary("realtime").timing(), 0)
    assert text == "no steps timed; overruns 0"
