#!/usr/bin/env python3
"""Lossless recording under load: two-process lock-step runs over udp_multicast, every frame counted.

    sudo python scripts/bench_lossless.py [--duration 120] [--cases none busy xcp live] [--base DIR]

Each case drives NEDC for ``--duration`` s with ``opener run`` (ECU and plant as two
processes, the recorder in the third) in a private network namespace of its own, then:

* ``none``: nothing else on the machine;
* ``busy``: three busy loops (one more than the machine has CPUs) for the whole run;
* ``xcp``: the ECU with ``--xcp`` and an XCP master as a third process on the bus
  (CONNECT, then GET_STATUS and SHORT_UPLOAD at ``--xcp-rate`` Hz);
* ``live``: ``--live`` with ``--clients`` (200) Foxglove WebSocket clients, each
  subscribed to every channel and reading.

For every node it prints the frames sent (the nodes' own counts; the XCP master's its
own) and the frames recorded of its ids, then replays the log (``opener replay``) and
prints its result. ``--base DIR`` runs the same cases with the code of another checkout
(e.g. ``git worktree add /tmp/base <commit>``) first, so before and after come from the
same machine in one run. Needs root, ``unshare``, ``ip`` and msgpack (the test extra).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHANNEL = "239.74.163.2"
NETNS = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$@\""
XCP_CMD, XCP_RES = 0x7F0, 0x7F1
LIVE_PORT = 18765


def _xcp_master(rate_hz: float, out: Path) -> int:
    """A raw XCP master on the bus: CONNECT, then GET_STATUS / SHORT_UPLOAD until the run's STOP sync (or
    SIGTERM); its count into ``out``. It stops at the STOP so that every command it sent was sent
    while the recorder records."""
    import can

    sys.path.insert(0, str(ROOT))
    from dbc.codec import default_codec
    from dbc.lockstep import FLAG_STOP, read_sync

    codec = default_codec()
    sync_id = codec["SIM_Sync"].frame_id

    bus = can.Bus(interface="udp_multicast", channel=CHANNEL, receive_own_messages=False)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    sent = 0
    period = 1.0 / rate_hz
    cmds = [bytes([0xFF, 0, 0, 0, 0, 0, 0, 0]), bytes([0xFD, 0, 0, 0, 0, 0, 0, 0]),
            bytes([0xF4, 4, 0, 0, 0, 0, 0x08, 0])]   # CONNECT, GET_STATUS, SHORT_UPLOAD 4 bytes at 0x80000
    while not stop.is_set():   # from the run's first sync on: the recorder is up before the plant starts
        msg = bus.recv(0.1)
        if msg is not None and msg.arbitration_id == sync_id:
            break
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        data = cmds[0] if k % 500 == 0 else cmds[1 + k % 2]
        try:
            bus.send(can.Message(arbitration_id=XCP_CMD, data=data, is_extended_id=False))
            sent += 1
        except can.CanError:
            pass
        k += 1
        while True:   # drain the answers (this master does not need them); the run's STOP ends it
            msg = bus.recv(0.0)
            if msg is None:
                break
            if msg.arbitration_id == sync_id:
                got = read_sync(codec, bytes(msg.data))
                if got is not None and got[1] & FLAG_STOP:
                    stop.set()
        rest = t0 + k * period - time.monotonic()
        if rest > 0:
            stop.wait(rest)
    bus.shutdown()
    out.write_text(str(sent))
    return 0


def _live_clients(n: int, port: int, stop: threading.Event, stats: dict) -> list[threading.Thread]:
    """``n`` Foxglove WebSocket clients (websockets, sync), each subscribing to every channel and reading."""
    import logging

    from websockets.sync.client import connect

    logging.getLogger("websockets").setLevel(logging.CRITICAL)   # a server that closes at the run's end is no error

    def client() -> None:
        deadline = time.monotonic() + 120
        ws = None
        while ws is None and not stop.is_set() and time.monotonic() < deadline:
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10,
                             close_timeout=1, max_size=None)
            except (OSError, Exception):  # noqa: BLE001 - the server is not up yet
                time.sleep(0.2)
        if ws is None:
            stats["failed"] = stats.get("failed", 0) + 1
            return
        stats["connected"] = stats.get("connected", 0) + 1
        subscribed = False
        got = 0
        try:
            while not stop.is_set():
                try:
                    msg = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(msg, str):
                    op = json.loads(msg)
                    if op.get("op") == "advertise":
                        subs = [{"id": c["id"], "channelId": c["id"]} for c in op["channels"]]
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        subscribed = True
                else:
                    got += 1
        except Exception:  # noqa: BLE001 - the server closed: the run ended
            pass
        finally:
            stats["messages"] = stats.get("messages", 0) + got
            stats["subscribed"] = stats.get("subscribed", 0) + int(subscribed)
            try:
                ws.close()
            except Exception:  # noqa: BLE001
                pass

    threads = [threading.Thread(target=client, daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    return threads


def _opener(base: Path | None) -> tuple[list[str], dict]:
    env = dict(os.environ)
    if base is not None:
        env["PYTHONPATH"] = str(base)
    return [sys.executable, "-m", "vehicle_sim.commands"], env


def run_case(case: str, duration: float, base: Path | None, work: Path, args) -> dict:
    cmd, env = _opener(base)
    log = work / f"{case}{'-base' if base else ''}.mcap"
    log.unlink(missing_ok=True)
    run = [*cmd, "run", "--cycle", "nedc", "--duration", str(duration), "-i", "udp_multicast", "-c", CHANNEL,
           "--no-reference", "--no-progress", "--json", "--log", str(log)]
    if case == "xcp":
        run.append("--xcp")
    if case == "live":
        run += ["--live", f"127.0.0.1:{LIVE_PORT}"]
    extra: list[subprocess.Popen] = []
    threads: list[threading.Thread] = []
    stop = threading.Event()
    live_stats: dict = {}
    count_file = work / "xcp_count"
    count_file.unlink(missing_ok=True)
    if case == "busy":
        extra = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(3)]
    t0 = time.monotonic()
    proc = subprocess.Popen(run, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=work)
    if case == "xcp":
        extra.append(subprocess.Popen([sys.executable, __file__, "--xcp-master", str(count_file),
                                       "--xcp-rate", str(args.xcp_rate)]))
    if case == "live":
        threads = _live_clients(args.clients, LIVE_PORT, stop, live_stats)
    out, err = proc.communicate()
    wall = time.monotonic() - t0
    for p in extra:
        p.send_signal(signal.SIGTERM)
    for p in extra:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
    stop.set()
    for t in threads:
        t.join(5)
    try:
        rep = json.loads(out)
    except json.JSONDecodeError:
        return {"case": case, "error": (err.decode(errors="replace").strip().splitlines() or ["no output"])[-1]}
    rec = rep.get("recorded_by_id", {})
    res: dict = {"case": case, "code": "base" if base else "this", "wall_s": wall, "exit": proc.returncode}
    for node, key in (("plant", "plant_tx_by_id"), ("ecu", "ecu_tx_by_id")):
        sent = rep.get(key) or {}
        res[f"{node}_sent"] = sum(sent.values())
        res[f"{node}_recorded"] = sum(min(n, rec.get(fid, 0)) for fid, n in sent.items())
    if case == "xcp":
        res["xcp_master_sent"] = int(count_file.read_text()) if count_file.exists() else None
        res["xcp_master_recorded"] = rec.get(hex(XCP_CMD), 0)
    if case == "live":
        res["live_clients"] = live_stats
    res["losses"] = rep.get("recorder_losses")
    rp = subprocess.run([*cmd, "replay", str(log), "--no-progress"], capture_output=True, env=env, cwd=work)
    lines = rp.stdout.decode(errors="replace").splitlines()
    res["replay"] = next((x.split("result: ", 1)[1] for x in lines if "result: " in x), rp.stderr.decode(errors="replace")[-200:])
    log.unlink(missing_ok=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=120.0, help="s of NEDC per case (default 120)")
    ap.add_argument("--cases", nargs="+", default=["none", "busy", "xcp", "live"], choices=["none", "busy", "xcp", "live"],
                    help="the load cases (default: all four)")
    ap.add_argument("--base", type=Path, metavar="DIR", help="also run the cases with the code of this checkout, first")
    ap.add_argument("--clients", type=int, default=200, help="live-view clients in the live case (default 200)")
    ap.add_argument("--xcp-rate", type=float, default=500.0, help="the XCP master's commands a second (default 500)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON lines")
    ap.add_argument("--xcp-master", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.xcp_master:
        return _xcp_master(args.xcp_rate, args.xcp_master)
    if not args.inside:
        if os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("ip"):
            print("bench_lossless: needs root, unshare and ip (a private network namespace for udp_multicast)",
                  file=sys.stderr)
            return 2
        return subprocess.run(["unshare", "-n", "sh", "-c", NETNS, "sh", sys.executable, __file__, "--inside",
                               *sys.argv[1:]]).returncode
    work = Path(tempfile.mkdtemp(prefix="bench-lossless-"))
    ok = True
    try:
        for base in ([args.base] if args.base else []) + [None]:
            for case in args.cases:
                r = run_case(case, args.duration, base, work, args)
                if args.json:
                    print(json.dumps(r), flush=True)
                    continue
                if "error" in r:
                    print(f"{case:5} {'base' if base else 'this'}: error: {r['error']}", flush=True)
                    ok = False
                    continue
                third = ""
                if "xcp_master_sent" in r:
                    third = f", XCP master sent {r['xcp_master_sent']} recorded {r['xcp_master_recorded']}"
                if "live_clients" in r:
                    lc = r["live_clients"]
                    third = (f", live clients {lc.get('subscribed', 0)} subscribed, {lc.get('messages', 0)} "
                             "messages delivered")
                lost = (r["plant_sent"] - r["plant_recorded"]) + (r["ecu_sent"] - r["ecu_recorded"])
                print(f"{case:5} {r['code']}: {r['wall_s']:6.1f} s wall; plant sent {r['plant_sent']} recorded "
                      f"{r['plant_recorded']}; ECU sent {r['ecu_sent']} recorded {r['ecu_recorded']}{third}; "
                      f"lost {lost}; losses seen {r['losses']}; replay {r['replay']}", flush=True)
                ok = ok and (base is not None or (lost == 0 and r["replay"] == "identical"))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
