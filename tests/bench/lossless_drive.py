"""Driven inside a private network namespace by tests/bench/test_lossless.py: one two-process
``opener run`` over udp_multicast under a load, then its log replayed; one JSON line out.

    python -m tests.bench.lossless_drive OUT_DIR --mode lockstep|realtime --duration S
        [--busy N] [--third-node HZ] [--stop-at S --stop-for S]

``--busy N``: N busy loops for the whole run. ``--forge``: a third node sends, at the run's
first tick, a forged SIM_Sync and a forged EM_Ack of a far tick (0xFFFFFE), and three copies of
an old VEH_Dynamics frame: what a node without keys can put on the bus. ``--third-node HZ``: a third node on the bus
sending XCP commands (the ECU runs ``--xcp``) until the run's STOP sync, counting what it
sent. ``--stop-at/--stop-for``: the recorder's process (``opener run``) stopped with SIGSTOP
``--stop-at`` seconds after the run's first sync, for ``--stop-for`` - a recorder starved of CPU;
the nodes, children of it, run on. (From the first sync, not from the start: beside a second job
the interpreters take seconds to start, and a stop before the drive holds nothing up.)"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from dbc.codec import default_codec
from dbc.lockstep import FLAG_STOP, ack_data, read_sync, sync_data

CHANNEL = "239.74.163.2"


def third_node(rate_hz: float, sent: list[int], stop: threading.Event) -> None:
    codec = default_codec()
    cmd, sync_id = codec["XCP_Cmd"].frame_id, codec["SIM_Sync"].frame_id
    bus = can.Bus(interface="udp_multicast", channel=CHANNEL)
    frames = [bytes([0xFF, 0, 0, 0, 0, 0, 0, 0]), bytes([0xFD, 0, 0, 0, 0, 0, 0, 0])]  # CONNECT, GET_STATUS
    try:
        # From the run's first sync on: the recorder opens its bus before the plant starts, so all
        # this node sends from then on is sent while the recorder records.
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == sync_id:
                break
        t0, k = time.monotonic(), 0
        while not stop.is_set():
            bus.send(can.Message(arbitration_id=cmd, data=frames[0] if k % 200 == 0 else frames[1], is_extended_id=False))
            sent[0] += 1
            k += 1
            while (msg := bus.recv(0.0)) is not None:
                if msg.arbitration_id == sync_id:
                    got = read_sync(codec, bytes(msg.data))
                    if got is not None and got[1] & FLAG_STOP:
                        stop.set()   # the run ends: all it sent, it sent while the recorder records
            rest = t0 + k / rate_hz - time.monotonic()
            if rest > 0:
                time.sleep(rest)
    finally:
        bus.shutdown()


def forger(done: threading.Event) -> None:
    codec = default_codec()
    sync_id, ack_id, dyn = codec["SIM_Sync"].frame_id, codec["EM_Ack"].frame_id, codec["VEH_Dynamics"].frame_id
    bus = can.Bus(interface="udp_multicast", channel=CHANNEL)
    try:
        first = None
        while first is None and not done.is_set():
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == dyn:
                first = bytes(msg.data)   # an old frame to copy later
            if msg is not None and msg.arbitration_id == sync_id and first is not None:
                break
        for fid, data in ((sync_id, sync_data(codec, 0xFFFFFE)), (ack_id, ack_data(codec, 0xFFFFFE, 1))):
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        time.sleep(0.5)
        for _ in range(3):
            bus.send(can.Message(arbitration_id=dyn, data=first or bytes(8), is_extended_id=False))
            time.sleep(0.05)
    finally:
        bus.shutdown()


def _die_with_parent() -> None:
    """A busy loop ends with this driver, however the driver ends (a test's timeout kills it)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)   # PR_SET_PDEATHSIG


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--mode", default="lockstep")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--busy", type=int, default=0)
    ap.add_argument("--third-node", type=float, default=0.0)
    ap.add_argument("--forge", action="store_true")
    ap.add_argument("--stop-at", type=float, default=0.0)
    ap.add_argument("--stop-for", type=float, default=0.0)
    a = ap.parse_args()
    log = a.out / "run.mcap"
    # Normal scheduling, whatever the test process was given (an in-process real-time run makes it
    # SCHED_FIFO as root): busy loops that inherited FIFO would never yield a CPU to anything else.
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_die_with_parent)
            for _ in range(a.busy)]
    cmd = [sys.executable, "-m", "vehicle_sim.commands", "run", "--cycle", "nedc", "--duration", str(a.duration),
           "--mode", a.mode, "-i", "udp_multicast", "-c", CHANNEL, "--no-reference", "--no-progress", "--json",
           "--log", str(log)]
    if a.third_node:
        cmd.append("--xcp")
    sent = [0]
    stop = threading.Event()
    watch = can.Bus(interface="udp_multicast", channel=CHANNEL) if a.stop_for else None
    try:
        rig = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        if watch is not None:   # the run's first sync, before this process forges any
            sync_id, t_end = default_codec()["SIM_Sync"].frame_id, time.monotonic() + 120
            while time.monotonic() < t_end and rig.poll() is None:
                msg = watch.recv(0.1)
                if msg is not None and msg.arbitration_id == sync_id:
                    break
            watch.shutdown()
        th = None
        if a.third_node:
            th = threading.Thread(target=third_node, args=(a.third_node, sent, stop), daemon=True)
            th.start()
        if a.forge:
            threading.Thread(target=forger, args=(stop,), daemon=True).start()
        if a.stop_for:
            time.sleep(a.stop_at)
            rig.send_signal(signal.SIGSTOP)
            time.sleep(a.stop_for)
            rig.send_signal(signal.SIGCONT)
        out, err = rig.communicate(timeout=600)
        stop.set()
        if th is not None:
            th.join(10)
    finally:
        for p in busy:
            p.kill()
    rp = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "replay", str(log), "--no-progress"],
                        capture_output=True, text=True, timeout=600)
    try:
        rep = json.loads(out)
    except json.JSONDecodeError:
        rep = {}
    print(json.dumps({"rc": rig.returncode, "report": rep, "err": err.decode(errors="replace")[-3000:],
                      "third_sent": sent[0], "replay_rc": rp.returncode, "replay_out": rp.stdout,
                      "replay_err": rp.stderr[-2000:], "log": str(log)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
