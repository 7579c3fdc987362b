#!/usr/bin/env python3
"""Speed of the CAN rig, measured in one run (the rig's speed targets).

    python scripts/bench_rig.py [--segment 60] [--no-ftp] [--rt-seconds 60] [--repeats 3]

Every row is the median of --repeats runs, each printed beside the raw rate of its
transport for the same frame pattern (the same frames per tick each way, pre-encoded,
no decoding, control or recording), measured in the same run, after each rig run:
on a noisy machine compare the ratios, not the rates.

1. lock-step ticks/s, all three nodes in one process on python-can's virtual bus
   (``opener run --embedded``; target >= 2000 ticks/s); its raw reference is the
   same three buses in one thread;
2. lock-step ticks/s, ECU and plant as two processes with the recorder, over the
   fastest cross-process bus available: vcan0 where it exists, else
   udp_multicast inside a private network namespace (this script re-executes
   itself under ``unshare -n``; needs root), else none (target >= 25x real time,
   2500 ticks/s, and >= 50 % of the raw rate);
3. a full FTP-75 in two-process lock-step with recording (target <= 100 s);
4. real-time wake-up lateness of both processes over --rt-seconds (target p99
   <= 1 ms, zero overruns, on an otherwise idle machine);
5. the same real-time run beside a babbling node (scripts/babble.py at --flood-hz,
   random ids, then only the rig's own ids with random payloads): the ECU's step
   lateness p99 and overruns next to row 4's, and the frames the babbler sent
   (skip with --no-flood).

Every row also says whether the recorder recorded every frame sent.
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
import time
from pathlib import Path

from dbc.bus.opening import default_bus_available, open_bus

try:
    from dbc.bus.frames import frame
except ImportError:  # an older tree without it (a "before" measurement with this script)
    import can

    def frame(arbitration_id: int, data: bytes):  # type: ignore[misc]
        return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
from dbc.codec import default_codec
from dbc.common.cli import OneLineParser
from dbc.lockstep import ack_data, sync_data

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
UDP_GROUP = "239.74.163.2"


def opener(*args: str, timeout: float = 3600) -> dict:
    p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", *args, "--json"], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)
    if p.returncode != 0:
        raise SystemExit(f"bench: opener {' '.join(args)} failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout)


def frame_pattern(ticks: int = 100) -> tuple[list[list[tuple[int, bytes]]], list[list[tuple[int, bytes]]]]:
    """Per tick, the frames each side sends in a real run (plant incl. sync, ECU incl. ack), pre-encoded."""
    codec = default_codec()
    plant = [m for m in codec.messages if set(m.senders) & {"VEHICLE", "INV_F", "INV_R", "BMS", "ESP", "CLUTCH"}]
    ecu = [m for m in codec.messages if "EM" in m.senders and m.name != "EM_Ack"]
    sync, ack = codec["SIM_Sync"], codec["EM_Ack"]
    a, b = [], []
    for k in range(ticks):
        due = lambda m: k % max(1, m.cycle_time_ms // 10) == 0  # noqa: E731
        a.append([(m.frame_id, m.encode({}, k)) for m in plant if due(m)] + [(sync.frame_id, sync_data(codec, k))])
        b.append([(m.frame_id, m.encode({}, k)) for m in ecu if due(m)] + [(ack.frame_id, ack_data(codec, k, 1))])
    return a, b


def raw_peer(interface: str, channel: str, ticks: int) -> None:
    """The ECU side of the raw reference: answer each sync with the ECU's frames + ack."""
    bus = open_bus({"interface": interface, "channel": channel})
    _, b = frame_pattern()
    msgs = [[frame(i, d) for i, d in tick] for tick in b]
    print("ready", flush=True)
    k = 0
    while k < ticks:
        m = bus.recv(timeout=10)
        if m is None:
            break
        if m.arbitration_id == 0x10:
            for x in msgs[k % len(msgs)]:
                bus.send(x)
            k += 1
    bus.shutdown()


def raw_rate(interface: str, channel: str, ticks: int = 6000) -> float:
    peer = subprocess.Popen([sys.executable, __file__, "--raw-peer", interface, channel, str(ticks)],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert peer.stdout is not None and peer.stdout.readline().strip() == "ready"
    bus = open_bus({"interface": interface, "channel": channel})
    a, _ = frame_pattern()
    msgs = [[frame(i, d) for i, d in tick] for tick in a]
    t0 = time.perf_counter()
    for k in range(ticks):
        for x in msgs[k % len(msgs)]:
            bus.send(x)
        while True:
            m = bus.recv(timeout=5)
            if m is None:
                raise SystemExit("bench: raw reference lost a frame")
            if m.arbitration_id == 0x11:
                break
    dt = time.perf_counter() - t0
    bus.shutdown()
    peer.wait(timeout=30)
    return ticks / dt


def raw_rate_virtual(ticks: int = 6000) -> float:
    """The raw reference of the embedded rig: plant, ECU and recorder buses on one virtual
    channel, served from one thread as the embedded lock-step serves them."""
    cfg = {"interface": "virtual", "channel": f"bench-raw-{os.getpid()}-{time.monotonic_ns()}"}
    plant, ecu, rec = (open_bus(cfg) for _ in range(3))
    a, b = frame_pattern()
    pa = [[frame(i, d) for i, d in tick] for tick in a]
    pb = [[frame(i, d) for i, d in tick] for tick in b]
    t0 = time.perf_counter()
    for k in range(ticks):
        for x in pa[k % len(pa)]:
            plant.send(x)
        while (m := ecu.recv(0.0)) is not None:
            if m.arbitration_id == 0x10:
                for x in pb[k % len(pb)]:
                    ecu.send(x)
        while (m := plant.recv(0.0)) is not None and m.arbitration_id != 0x11:
            pass
        while rec.recv(0.0) is not None:
            pass
    dt = time.perf_counter() - t0
    for x in (plant, ecu, rec):
        x.shutdown()
    return ticks / dt


def med(xs: list[float]) -> float:
    return statistics.median(xs)


def spread(xs: list[float], fmt: str = "{:.0f}") -> str:
    return "" if len(xs) < 2 else " [" + ", ".join(fmt.format(x) for x in xs) + "]"


def recorded(r: dict) -> str:
    sent = r["plant_tx_frames"] + r["ecu_tx_frames"]
    return f"recorded {r['recorded_frames']} of {sent} frames"


def flooded_run(bus: list[str], ids: str, hz: float, seconds: float, log: Path) -> tuple[dict, int]:
    """Row 4's real-time run beside scripts/babble.py on the same bus; (the run's report, frames babbled)."""
    babbler = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "babble.py"), *bus, "--rate", str(hz),
                                "--ids", ids], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        r = opener("run", "--cycle", "hwfet", "--duration", str(seconds), "--mode", "realtime", *bus, "--log", str(log))
    finally:
        babbler.terminate()
        out, _ = babbler.communicate(timeout=30)
    log.unlink(missing_ok=True)
    last = out.strip().splitlines()[-1:] or ["{}"]
    return r, int(json.loads(last[0]).get("sent", 0))


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segment", type=float, default=60.0, help="seconds of cycle for the tick-rate runs")
    ap.add_argument("--no-ftp", action="store_true", help="skip the full FTP-75 run")
    ap.add_argument("--rt-seconds", type=float, default=60.0, help="seconds of each real-time run (default 60)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per row; each row prints their median (default 3)")
    ap.add_argument("--no-flood", action="store_true", help="skip row 5, the real-time run beside a babbling node")
    ap.add_argument("--flood-hz", type=float, default=2000.0, help="the babbler's frame rate in row 5 (default 2000)")
    ap.add_argument("--raw-peer", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--in-netns", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.raw_peer:
        raw_peer(a.raw_peer[0], a.raw_peer[1], int(a.raw_peer[2]))
        return 0
    if a.repeats < 1:
        ap.error("--repeats must be 1 or more")

    if default_bus_available():
        bus = ["-i", "socketcan", "-c", "vcan0"]
    elif a.in_netns:
        bus = ["-i", "udp_multicast", "-c", UDP_GROUP]
    elif os.geteuid() == 0 and shutil.which("unshare"):
        setup = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
        argv = " ".join([sys.executable, __file__, "--in-netns", *sys.argv[1:]])
        return subprocess.call(["unshare", "-n", "sh", "-c", f"{setup} && {argv}"])
    else:
        bus = None
    tmp = Path(tempfile.mkdtemp(prefix="opener-bench-"))
    seg = ["--cycle", "ftp75", "--duration", str(a.segment), "--strategy", "BM13"]
    ticks = int(a.segment * 100) + 1
    n = a.repeats
    print(f"rig speed, {a.segment:g} s of FTP-75 ({ticks} ticks), BM13, recording on; medians of {n}; "
          f"python {sys.version.split()[0]}")
    rig, raw, rec = [], [], []
    for i in range(n):
        r = opener("run", *seg, "--embedded", "--log", str(tmp / f"e{i}.mcap"))
        rig.append(ticks / r["wall_s"])
        rec.append(recorded(r))
        raw.append(raw_rate_virtual(ticks))
    emb, emb_raw = med(rig), med(raw)
    print(f"  1. one process, virtual bus:        {emb:7.0f} ticks/s ({emb / 100:.1f}x real time; target >= 2000)"
          f"{spread(rig)}; raw virtual bus {emb_raw:.0f} ticks/s{spread(raw)}, rig = {emb / emb_raw * 100:.0f} % of it; "
          f"{rec[-1]}")
    if bus is None:
        print("  2-4. no cross-process bus here (no vcan0, no root for a private network namespace)")
        return 0
    transport = f"{bus[1]}:{bus[3]}"
    rig, raw, ratio, rec = [], [], [], []
    for i in range(n):
        r = opener("run", *seg, *bus, "--log", str(tmp / f"t{i}.mcap"))
        rig.append(ticks / r["wall_s"])
        rec.append(recorded(r))
        raw.append(raw_rate(bus[1], bus[3], ticks))
        ratio.append(rig[-1] / raw[-1] * 100)
    two = med(rig)
    print(f"  2. two processes, {transport}: {two:7.0f} ticks/s ({two / 100:.1f}x real time; target >= 25x){spread(rig)}; "
          f"raw {med(raw):.0f} ticks/s{spread(raw)}; lock-step = {med(ratio):.0f} % of it (target >= 50 %)"
          f"{spread(ratio)}; {'; '.join(rec)}")
    if not a.no_ftp:
        walls, raw, rec = [], [], []
        for i in range(n):
            r = opener("run", "--cycle", "ftp75", "--strategy", "BM13", *bus, "--log", str(tmp / f"ftp{i}.mcap"))
            (tmp / f"ftp{i}.mcap").unlink(missing_ok=True)
            walls.append(r["wall_s"])
            rec.append(recorded(r))
            raw.append(raw_rate(bus[1], bus[3], ticks))
        w = med(walls)
        print(f"  3. full FTP-75 (2474 s), two processes with recording: {w:.0f} s wall "
              f"({2474 / w:.1f}x real time; target <= 100 s){spread(walls)}; raw {med(raw):.0f} ticks/s{spread(raw)} "
              f"(the full cycle at the raw rate: {247401 / med(raw):.0f} s); {'; '.join(rec)}")
    rs = []
    for i in range(n):
        rs.append(opener("run", "--cycle", "hwfet", "--duration", str(a.rt_seconds), "--mode", "realtime", *bus,
                         "--log", str(tmp / f"rt{i}.mcap")))

    def m(key: str) -> float:
        return med([r.get(key) or 0 for r in rs])
    print(f"  4. real time, {a.rt_seconds:g} s: ECU lateness p50 {m('ecu_lateness_p50_us'):.0f} us, "
          f"p99 {m('ecu_lateness_p99_us'):.0f} us{spread([r.get('ecu_lateness_p99_us') or 0 for r in rs])}, "
          f"max {m('ecu_lateness_max_us'):.0f} us, overruns {[r.get('ecu_overruns') for r in rs]}; "
          f"plant p99 {m('plant_lateness_p99_us'):.0f} us, overruns {[r.get('plant_overruns') for r in rs]} "
          f"({rs[-1].get('ecu_rt_note')}; target p99 <= 1 ms, 0 overruns); {recorded(rs[-1])}")
    if not a.no_flood:
        calm_step, calm_late = m("ecu_step_p99_us"), m("ecu_lateness_p99_us")
        print(f"     (row 4's ECU step p99 {calm_step:.0f} us, lateness p99 {calm_late:.1f} us: the calm reference of row 5)")
        for ids in ("random", "rig"):
            fl: list[dict] = []
            sent: list[float] = []
            for i in range(n):
                r, babbled = flooded_run(bus, ids, a.flood_hz, a.rt_seconds, tmp / f"fl{ids}{i}.mcap")
                fl.append(r)
                sent.append(babbled)

            def f(key: str, rows: list[dict] = fl) -> list[float]:
                return [r.get(key) or 0 for r in rows]
            step, late = med(f("ecu_step_p99_us")), med(f("ecu_lateness_p99_us"))
            print(f"  5. real time beside a {a.flood_hz:g} Hz babbler ({ids} ids; {med(sent):.0f} frames sent): ECU step "
                  f"p99 {step:.0f} us{spread(f('ecu_step_p99_us'))} ({step / calm_step if calm_step else float('nan'):.2f}x "
                  f"row 4's), lateness p99 {late:.1f} us{spread(f('ecu_lateness_p99_us'), '{:.1f}')}, overruns "
                  f"{[r.get('ecu_overruns') for r in fl]}; steps {[r.get('ecu_steps') for r in fl]}; foreign frames "
                  f"reaching the ECU's code {[r.get('ecu_foreign_frames') for r in fl]}")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
