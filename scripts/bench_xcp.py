#!/usr/bin/env python3
"""What XCP measurement costs the ECU: its 10 ms step with a 10-signal DAQ list running, beside without.

    python scripts/bench_xcp.py [--seconds 30] [--repeats 3] [--bus classical|fd|both]

The two-process rig in real time (``opener run --mode realtime``: the ECU on its
own 10 ms clock, as in the car) on FTP-75, three ways, interleaved repeat by
repeat so that the machine's noise falls on all three alike:

* ``off``   - the ECU without XCP;
* ``idle``  - ``--xcp``, no master on the bus (the slave's presence);
* ``daq``   - ``--xcp`` and scripts/xcp_session.py in a third process measuring
  10 signals (FLOAT32 and ULONG, 4 bytes each: one a DTO, as an ODT holds 7
  bytes on classical CAN, so 10 DTOs a cycle) on the 10 ms event, connected
  before the ECU's first step, unlocked with seed & key; at the least prescaler
  the ECU's DAQ budget allows (6 on classical CAN at 500 kbit/s: 1.67 DTOs a
  step, 4.5 % of the bus; a prescaler of 1, 27 %, is refused at START).

--bus fd (and both, after the classical runs): the same on a CAN FD bus (``--fd``, the
rig and the master): the ECU's DTOs are FD frames of up to 64 bytes, the ten signals and their
time stamp one 48-byte frame, at the least prescaler the FD budget allows (4: 0.8 % of the bus).

Per run: the ECU's step time p50/p99 (the tick's work: inputs, the step, its
frames, and with DAQ the sampling and the DTOs; EM_Timing's figure) and its
wake-up lateness p99, its overruns; the bus load at 500 kbit/s of what the run
put on the bus (every recorded frame, worst-case bit stuffing, scripts/bus_load.py's
frame_bits; an FD frame with its data phase at 2 Mbit/s, firmware_py/xcp/slave.py's fd_frame_bits). Printed: the median over the repeats, and the DAQ rows' ratio to
``off`` measured in the same run.

Bus: vcan0 where it exists, else udp_multicast in a private network namespace
(the script re-executes itself under ``unshare -n``; needs root).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

from dbc.bus.opening import interface_exists, socketcan_available
from dbc.common.cli import OneLineParser

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from bus_load import frame_bits  # noqa: E402

DAQ_SIGNALS = ("tick,u_f,torque_cmd_front_nm,torque_cmd_rear_nm,torque_demand_nm,t_stat_front_est_c,"
               "t_stat_rear_est_c,switch_count,rear_speed_rpm,battery_voltage_v")
NETNS = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def bus_args() -> list[str] | None:
    if socketcan_available() and interface_exists("vcan0"):
        return ["-i", "socketcan", "-c", "vcan0"]
    if os.environ.get("OPENER_BENCH_NETNS") == "1":
        return ["-i", "udp_multicast", "-c", "239.74.163.2"]
    return None


def one_run(kind: str, seconds: float, bus: list[str], a2l: Path, tmp: Path) -> dict:
    """One real-time run of ``kind`` (off, idle, daq) on ``bus`` (the rig's and the master's bus arguments)."""
    log = tmp / f"{kind}-{time.monotonic_ns()}.mcap"
    cmd = [sys.executable, "-m", "vehicle_sim.commands", "run", "--mode", "realtime", "--no-reference", "--cycle", "ftp75",
           "--duration", str(seconds), *bus, "--log", str(log), "--json"]
    if kind != "off":
        cmd.append("--xcp")
    sess = None
    sess_json = tmp / "session.json"
    if kind == "daq":
        # The master first, the rig once it is connecting: the DAQ list runs from the ECU's first steps.
        sess = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "xcp_session.py"), *bus, "--a2l", str(a2l),
                                 "--daq", DAQ_SIGNALS, "--max-s", str(seconds + 60), "--quiet-s", "2",
                                 "--json", str(sess_json)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        for line in sess.stderr:
            if "connecting" in line:
                break
        # keep its stderr drained: a full pipe would stop the master mid-run
        sess_err: list[str] = []
        drain = threading.Thread(target=lambda: sess_err.append(sess.stderr.read()), daemon=True)
        drain.start()
    rig = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    out, err = rig.communicate(timeout=seconds * 4 + 120)
    if rig.returncode != 0:
        raise SystemExit(f"bench_xcp: the rig failed: {err.strip().splitlines()[-1] if err.strip() else rig.returncode}")
    daq_samples = None
    if sess is not None:
        sess.stdout.read()
        sess.wait(timeout=120)
        drain.join(timeout=10)
        if sess.returncode != 0:
            lines = "".join(sess_err).strip().splitlines()
            print(f"  (the master failed: {lines[-1] if lines else sess.returncode})", flush=True)
        daq_samples = len(json.loads(sess_json.read_text())["samples"]) if sess.returncode == 0 else 0
    rep = json.loads(out)
    load, duration = bus_load(log)
    log.unlink(missing_ok=True)
    return {"step_p50_us": rep.get("ecu_step_p50_us"), "step_p99_us": rep.get("ecu_step_p99_us"),
            "lateness_p99_us": rep.get("ecu_lateness_p99_us"), "overruns": rep.get("ecu_overruns"),
            "bus_load_pct": load, "daq_samples": daq_samples, "duration_s": duration}


def bus_load(log: Path, bitrate: int = 500_000) -> tuple[float, float]:
    from vehicle_sim.bench.logs.mcap_reader import iter_frames

    sizes: Counter = Counter()
    t0 = t1 = None
    for t, _fid, data, d in iter_frames(log):
        sizes[(len(data), bool(d.get("is_fd")))] += 1
        t0 = t if t0 is None else t0
        t1 = t
    dur = (t1 - t0) / 1e9 if t0 is not None and t1 > t0 else float("nan")
    bits = 0.0
    for (n, fd), c in sizes.items():
        if fd:   # an FD frame: its data phase at the usual 2 Mbit/s (imported only where the log has one)
            from firmware_py.xcp.protocol import DATA_BITRATE_FD, fd_frame_bits

            bits += fd_frame_bits(n, bitrate, DATA_BITRATE_FD) * c
        else:
            bits += frame_bits(n) * c
    return 100.0 * bits / dur / bitrate, dur


def main() -> int:
    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each real-time run (s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bus", choices=("classical", "fd", "both"), default="both",
                    help="classical CAN, CAN FD (--fd), or both one after the other")
    a = ap.parse_args()
    if a.seconds <= 0 or a.repeats < 1:
        ap.error("--seconds above 0 and --repeats at least 1")
    bus = bus_args()
    if bus is None:
        if os.geteuid() != 0 or not shutil.which("unshare"):
            print("bench_xcp: no vcan0, and no root for a private network namespace: nothing to measure on",
                  file=sys.stderr)
            return 1
        env = dict(os.environ, OPENER_BENCH_NETNS="1")
        return subprocess.run(["unshare", "-n", "sh", "-c", f"{NETNS} && exec \"$@\"", "sh", sys.executable,
                               *sys.argv], env=env).returncode
    with tempfile.TemporaryDirectory(prefix="bench-xcp-") as d:
        tmp = Path(d)
        a2l = tmp / "em.a2l"
        subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "a2l", "-o", str(a2l)], check=True, cwd=ROOT,
                       capture_output=True)
        for name, extra in (("classical CAN", []), ("CAN FD", ["--fd"])):
            if a.bus != "both" and (a.bus == "fd") != bool(extra):
                continue
            print(f"{name}:", flush=True)
            report(a, [*bus, *extra], name, a2l, tmp)
    return 0


def report(a: argparse.Namespace, bus: list[str], name: str, a2l: Path, tmp: Path) -> None:
    """The three kinds of run, interleaved repeat by repeat, on ``bus``; their medians and ratios printed."""
    runs: dict[str, list[dict]] = {"off": [], "idle": [], "daq": []}
    for r in range(a.repeats):
        for kind in runs:
            res = one_run(kind, a.seconds, bus, a2l, tmp)
            runs[kind].append(res)
            print(f"  repeat {r + 1} {kind:4s}: step p50 {res['step_p50_us']:.1f} us p99 {res['step_p99_us']:.1f} us, "
                  f"lateness p99 {res['lateness_p99_us']:.0f} us, overruns {res['overruns']}, bus load "
                  f"{res['bus_load_pct']:.1f} %" + (f", {res['daq_samples']} DAQ samples" if kind == "daq" else ""),
                  flush=True)
    med = {k: {f: statistics.median(x[f] for x in v) for f in ("step_p50_us", "step_p99_us", "lateness_p99_us",
                                                                  "overruns", "bus_load_pct")} for k, v in runs.items()}
    print(f"\nbench_xcp: {name}, real time, FTP-75, {a.seconds:g} s a run, {a.repeats} repeats (medians), "
          f"bus {' '.join(bus)}")
    print(f"{'':28s} {'step p50 us':>12s} {'step p99 us':>12s} {'lateness p99 us':>16s} {'overruns':>9s} {'bus load %':>11s}")
    names = {"off": "without XCP", "idle": "--xcp, no master", "daq": "--xcp, 10-signal DAQ list"}
    for k, m in med.items():
        print(f"{names[k]:28s} {m['step_p50_us']:12.1f} {m['step_p99_us']:12.1f} {m['lateness_p99_us']:16.0f} "
              f"{m['overruns']:9.0f} {m['bus_load_pct']:11.1f}")
    ratios = [d["step_p99_us"] / o["step_p99_us"] for d, o in zip(runs["daq"], runs["off"])]
    print(f"step p99 with the DAQ list / without XCP, per repeat: {', '.join(f'{x:.2f}' for x in ratios)}; "
          f"median {statistics.median(ratios):.2f}; the DAQ list's p99 is {med['daq']['step_p99_us'] / 1e4:.1%} of "
          "the 10 ms period\n", flush=True)


if __name__ == "__main__":
    sys.exit(main())
