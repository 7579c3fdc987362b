"""No run destroys a log, and a recording ends when it is told to (hostile input and data safety).

* default log names cannot collide (time, pid, run number, random token; files opened O_EXCL);
* an existing --log / record FILE is refused unless --overwrite;
* ``opener record`` stops within 100 ms of SIGINT/SIGTERM under a 2000 frames/s flood, with a complete,
  indexed log; Ctrl-C exits 130 after writing what it has.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_frames
from vehicle_sim.bench.rig.config import default_log_path
from vehicle_sim.commands import main

ROOT = Path(__file__).resolve().parents[2]

# A child: a 2000 frames/s flood on a virtual bus and `opener record` on it, in one process
# (python-can's virtual bus reaches only within a process). The signal handler `record`
# installs is wrapped to note when the signal arrived; the child prints how long the
# command took from there to its return.
FLOOD_CHILD = r"""
import signal, sys, threading, time
import can
from vehicle_sim.commands import main

seen = {}
_signal = signal.signal
def wrapped(signum, handler):
    if callable(handler):
        def h(s, f, _h=handler):
            seen.setdefault("t", time.monotonic())
            _h(s, f)
        return _signal(signum, h)
    return _signal(signum, handler)
signal.signal = wrapped

done = threading.Event()
bus = can.Bus(interface="virtual", channel="flood")  # open before record is: alone there, record is refused
def flood():
    period, n, t0 = 1 / 2000, 0, time.monotonic()
    while not done.is_set():
        bus.send(can.Message(arbitration_id=0x123, data=n.to_bytes(8, "little"), is_extended_id=False))
        n += 1
        rest = t0 + n * period - time.monotonic()
        if rest > 0:
            time.sleep(rest)
    bus.shutdown()
threading.Thread(target=flood, daemon=True).start()
rc = main(["record", "-i", "virtual", "-c", "flood", sys.argv[1]])
t_ret = time.monotonic()
done.set()
print("STOP_MS", (t_ret - seen["t"]) * 1000 if "t" in seen else -1, "RC", rc, flush=True)
sys.exit(rc)
"""


def _in_process(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(args))
        except SystemExit as exc:
            rc = exc.code
    return rc, out.getvalue(), err.getvalue()


def test_default_log_names_never_collide():
    names = {default_log_path("nedc", "BM13", "lockstep") for _ in range(200)}
    assert len(names) == 200
    assert all(f"-{os.getpid()}-" in p.name for p in names)


@pytest.mark.parametrize("command", [["run", "--cycle", "nedc", "--duration", "1", "--embedded", "--log"],
                                     ["record", "-i", "virtual", "-c", "x", "--duration", "0.1"]])
def test_an_existing_log_is_refused_unless_overwrite(tmp_path, command):
    f = tmp_path / "precious.mcap"
    f.write_bytes(b"a log someone cares about")
    # A node of this process on record's virtual bus: alone on it, record is refused (nothing could send there).
    with can.Bus(interface="virtual", channel="x"):
        rc, _out, err = _in_process(*command, str(f))
        assert rc == 2, err
        assert len(err.strip().splitlines()) == 1 and "exists" in err and "--overwrite" in err
        assert f.read_bytes() == b"a log someone cares about"
        rc, _out, err = _in_process(*command, str(f), "--overwrite")
    assert rc == 0, err
    assert f.read_bytes()[:8] == b"\x89MCAP0\r\n" and f.read_bytes()[-8:] == b"\x89MCAP0\r\n"


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 0)])
def test_record_stops_within_100_ms_of_a_signal_under_a_flood(tmp_path, sig, status):
    f = tmp_path / "flood.mcap"
    proc = subprocess.Popen([sys.executable, "-c", FLOOD_CHILD, str(f)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t_end = time.monotonic() + 120
    while not (f.exists() and f.stat().st_size > 0) and time.monotonic() < t_end and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(1.5)  # ~3000 frames recorded
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    stop_ms = float(out.split("STOP_MS")[1].split()[0])
    assert 0 <= stop_ms < 100, out
    # complete and indexed: the summary is there, and every frame reads back
    with open(f, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.chunk_indexes
    rr = ReadReport()
    frames = [d for _, _, d, _ in iter_frames(f, rr)]
    assert not rr.truncated and len(frames) > 1000
    counters = [int.from_bytes(d, "little") for d in frames]
    assert counters == list(range(counters[0], counters[0] + len(counters)))  # none lost in between


def test_two_runs_started_together_keep_both_logs_and_both_replay_byte_exact(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "vehicle_sim.commands", "run", "--no-reference", "--cycle", "nedc", "--duration", "4", "--embedded",
           "--json"]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(2)]
    reps = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        reps.append(json.loads(out.strip().splitlines()[-1]))
    logs = [Path(r["log"]) for r in reps]
    assert logs[0] != logs[1] and all(p.exists() for p in logs)
    try:
        for log in logs:
            rc, out, err = _in_process("replay", str(log))
            assert rc == 0 and "identical" in out, out + err
    finally:
        for log in logs:
            log.unlink()


def test_ctrl_c_of_opener_run_exits_130_with_the_log_written(tmp_path):
    log = tmp_path / "int.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", "run", "--no-reference", "--cycle", "nedc", "--embedded",
                             "--log", str(log), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t_end = time.monotonic() + 120
    while not (log.exists() and log.stat().st_size > 50_000) and time.monotonic() < t_end:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    rep = json.loads(out)
    assert rep["stopped_early"]
    rr = ReadReport()
    n = sum(1 for _ in iter_frames(log, rr))
    assert not rr.truncated and n == rep["recorded_frames"] > 0
