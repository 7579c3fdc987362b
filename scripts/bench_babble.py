#!/usr/bin/env python3
"""The ECU's CPU per frame of a babbling node, without and with its acceptance filters.

    python scripts/bench_babble.py [-i virtual|udp_multicast|socketcan] [-n 20000]

A sender on the same bus puts ``-n`` frames on ids the ECU does not consume (random 11-bit
ids outside its receive list), in batches; the ECU (``EcuRuntime``, lock-step, with its
freshness session) takes in what reaches it with ``pump``; the figure is the ECU thread's
CPU time (``time.thread_time``) over the frames sent. "before": the bus opened as before
acceptance filters (every frame reaches the ECU's code, which counts and ignores it);
"after": opened with the ECU's ids as filters (SocketCAN: in the kernel; virtual and
udp_multicast: in python-can). Then the same for forged frames on SIM_Sync's id (random
payloads), before and after the per-tick MAC budget. udp_multicast needs a private network
namespace: as root this script re-executes itself under ``unshare -n`` (loopback only).
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from dbc.bus.opening import open_bus  # noqa: E402
from dbc.codec import default_codec  # noqa: E402
from firmware_py.can_io import receive_ids  # noqa: E402
from firmware_py.core.calibration import load_calibration  # noqa: E402
from firmware_py.core.energy_manager import EnergyManager  # noqa: E402
from firmware_py.runtime import EcuRuntime  # noqa: E402
from vehicle_sim.node.can_node import PlantPort, plant_receive_ids  # noqa: E402

NETNS = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
BATCH = 200


def _session(rt: EcuRuntime, port: PlantPort, plant_bus) -> None:
    port.start_session()
    t_end = time.monotonic() + 5
    while port.secoc.starting and time.monotonic() < t_end:
        rt.pump()
        while (m := plant_bus.recv(0.005)) is not None:
            port.handle(m)
    rt.pump()


def measure(cfg: dict, filtered: bool, n: int, on_sync: bool, budget: bool) -> float:
    """µs of ECU CPU per frame sent."""
    codec = default_codec()
    consumes = receive_ids(codec) if filtered else None
    ecu_bus = open_bus(cfg, consumes=consumes)
    plant_bus = open_bus(cfg, consumes=plant_receive_ids(codec) if filtered else None)
    sender = open_bus(cfg)
    try:
        rt = EcuRuntime(EnergyManager(load_calibration(), "BM13"), codec, ecu_bus)
        rt._begin_lockstep(True)
        port = PlantPort(codec, plant_bus)
        _session(rt, port, plant_bus)
        if not budget:
            rt.cmac_budget.secured = set()   # as before the budget: every frame verified
        mine = receive_ids(codec) | {m.frame_id for m in codec.messages}
        rng = random.Random(7)
        foreign = [i for i in range(0x800) if i not in mine]
        sync_id = codec["SIM_Sync"].frame_id
        cpu = 0.0
        for _ in range(n // BATCH):
            for _ in range(BATCH):
                fid = sync_id if on_sync else rng.choice(foreign)
                sender.send(can.Message(arbitration_id=fid, data=rng.randbytes(8), is_extended_id=False))
            time.sleep(0.003)  # the frames reach the ECU's queue (the sender's CPU is not counted)
            t0 = time.thread_time()
            rt.pump()
            cpu += time.thread_time() - t0
        return cpu / (n // BATCH * BATCH) * 1e6
    finally:
        for b in (ecu_bus, plant_bus, sender):
            b.shutdown()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-i", "--interface", default="virtual", choices=("virtual", "udp_multicast", "socketcan"))
    ap.add_argument("-c", "--channel", default=None)
    ap.add_argument("-n", type=int, default=20000, help="frames per measurement (default 20000)")
    ap.add_argument("--in-netns", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.interface == "udp_multicast" and not a.in_netns:
        if os.geteuid() != 0 or not shutil.which("unshare"):
            raise SystemExit("bench: udp_multicast needs a private network namespace (root, unshare)")
        argv = " ".join([sys.executable, __file__, "--in-netns", *sys.argv[1:]])
        return subprocess.call(["unshare", "-n", "sh", "-c", f"{NETNS} && {argv}"])
    channel = a.channel or {"virtual": f"bab-{os.getpid()}", "udp_multicast": "239.74.163.11", "socketcan": "vcan0"}[a.interface]
    cfg = {"interface": a.interface, "channel": channel}
    print(f"ECU CPU per frame of a babbling node on {a.interface}:{channel}, {a.n} frames each, python {sys.version.split()[0]}")
    before = measure(cfg, False, a.n, False, True)
    after = measure(cfg, True, a.n, False, True)
    print(f"  foreign ids (not in the ECU's receive list): before filters {before:.2f} us/frame, "
          f"with filters {after:.2f} us/frame")
    before = measure(cfg, True, a.n, True, False)
    after = measure(cfg, True, a.n, True, True)
    print(f"  forged SIM_Sync (random payloads, authenticated id): every MAC verified {before:.2f} us/frame, "
          f"with the per-tick MAC budget {after:.2f} us/frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
