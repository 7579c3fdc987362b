#!/usr/bin/env python3
"""What the SecOC authentication costs, measured in one run.

    python scripts/bench_secoc.py [--repeats 3] [--duration 300] [--segments 3] [--segment 60] [--quick]

On = dbc/opener.dbc (SecOC profile 1 on SIM_Sync, EM_Ack, VEH_Pedals, ESP_Brake,
EM_TorqueCmd; the development keys); off = tests/data/opener_e2e_only.dbc, the
matrix before authentication (E2E CRC + alive counter only).

1. Per-frame cost, µs/frame (the median of --micro-repeats runs of many frames;
   the two layouts interleaved): SecOC.sign, SecOC.verify of a genuine frame and
   of a forged one (the worst case: every candidate freshness value of the
   acceptance window checked, then the stale check), the CMAC alone, against the
   E2E path (codec encode incl. counter + CRC, E2EReceiver.check); and the
   CMAC with a new object per frame, what SecOC's prepared one saves.
2. The ECU's 10 ms tick, on vs off, interleaved tick by tick over one drive of
   the offline plant (--cycle, first --duration s), both ECUs fed the frames of
   the same sensors: the real PlantPort encodes (and signs) the plant's frames
   and SIM_Sync into an in-memory queue, the real EcuRuntime.handle_lockstep
   takes them in (InputAssembler.update incl. supervision and verification, the
   sync's verification, em.step, OutputEncoder.frames incl. signing, EM_Ack),
   its frames go back to the plant the same way. "Tick" = all of that for one
   tick; "em.step" = the control code alone; "frames" = tick - em.step. Not in
   it: the transport (a socket's send/recv syscalls), the recorder. Run as the
   real-time ECU loop runs (dbc.common.rate.quiet_interpreter: no cyclic
   GC during the loop). Two clocks: wall (perf_counter, what the deadline
   sees) and this thread's CPU time (thread_time: without the time other
   processes of a shared machine took the CPU). p50/p99/max per repeat, the
   median over --repeats. Target: the tick < 50 µs p99. Then the MAC's cost
   per frame inside the tick: one more drive (at most 60 s) with the on ECU's
   SecOC.sign/verify and its CMACs timed call by call (the timers' own cost,
   measured, included).
3. Bus load at 500 kbit/s from each DBC (DLC and GenMsgCycleTime; SIM_Sync and
   EM_Ack are sent once per 10 ms tick; the freshness handshake only at the
   start), classic CAN 11-bit frames with worst-case bit stuffing
   (scripts/bus_load.py). Target <= 35 %.
4. Two-process lock-step (opener run -i udp_multicast, recording on, inside a
   private network namespace: unshare -n, needs root), --segments runs of
   --segment s of the cycle each way, alternating; the wall time of the drive
   (the report's wall_s) and the simulated s per wall s, medians and their
   ratio, and the CPU time of all the run's processes (less sensitive to the
   other jobs of a shared machine). The frame counts the nodes report and the
   recorded logs' cross-check 3.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np
from bus_load import frame_bits  # scripts/bus_load.py: this script's directory is on sys.path
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from dbc.bus.keys import load_keys, session_pair
from dbc.codec import load_rig_codec
from dbc.common.cli import OneLineParser
from dbc.common.rate import quiet_interpreter
from dbc.e2e import E2EReceiver
from dbc.lockstep import HELLO_TICK
from dbc.secoc import ACCEPT_WINDOW, MAC_BYTES
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.runtime import EcuRuntime
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.node.can_node import PlantPort
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params

ROOT = Path(__file__).resolve().parents[1]
OFF_DBC = ROOT / "tests" / "data" / "opener_e2e_only.dbc"
UDP_GROUP = "239.74.163.9"
NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
WARMUP_TICKS = 100      # the first second of a drive is left out of the tick statistics
TICK_TARGET_US = 50.0
LOAD_TARGET_PCT = 35.0


def med(xs) -> float:
    return float(statistics.median(xs))


# -- 1. per frame ----------------------------------------------------------------------------
def _per_call_us(fn, args_list) -> float:
    """µs per call of fn(*args) over args_list (one timed loop)."""
    t0 = time.perf_counter_ns()
    for a in args_list:
        fn(*a)
    return (time.perf_counter_ns() - t0) / 1e3 / len(args_list)


def per_frame(on, off, n: int, repeats: int) -> dict[str, float]:
    """Median µs/frame of each operation; on/off interleaved within every repeat."""
    plant, ecu = session_pair(on)
    cmd_on, cmd_off = on["EM_TorqueCmd"], off["EM_TorqueCmd"]
    ped_on, ped_off = on["VEH_Pedals"], off["VEH_Pedals"]
    cmd_vals = {"torque_cmd_front_nm": 41.5, "torque_cmd_rear_nm": 120.25, "front_clutch_close": 1, "sync_request": 0}
    ped_vals = {"accel_pedal_pct": 23.4, "brake_pedal_pct": 0.0}
    mac = ecu._mac[cmd_on.senders[0]]
    mac_input = bytes(14)   # SecOCDataId (2) | authentic bytes (4) | freshness value (8)
    key = load_keys().keys[cmd_on.senders[0]]

    def new_cmac(data: bytes) -> bytes:  # what _Cmac's prepared object saves: building one per frame
        c = cmac.CMAC(algorithms.AES(key))
        c.update(data)
        return c.finalize()[:MAC_BYTES]
    res: dict[str, list[float]] = {}

    def add(key, v):
        res.setdefault(key, []).append(v)

    rx_off = E2EReceiver(ped_off)
    rx_on = E2EReceiver(ped_on, ecu)
    k_off = 0
    for _ in range(repeats):
        body = cmd_on.encode(cmd_vals, 0)
        add("encode_on", _per_call_us(cmd_on.encode, [(cmd_vals, 0)] * n))
        add("encode_off", _per_call_us(cmd_off.encode, [(cmd_vals, i & 0xF) for i in range(n)]))
        add("sign", _per_call_us(ecu.sign, [(cmd_on, body)] * n))
        add("cmac", _per_call_us(mac.tag, [(mac_input,)] * n))
        add("cmac_new", _per_call_us(new_cmac, [(mac_input,)] * n))
        # genuine frames in order, as the receiver sees them (SecOC.verify alone, then E2EReceiver.check around it)
        auth = ped_on.encode(ped_vals, 0)
        frames = [plant.sign(ped_on, auth) for _ in range(n)]
        add("verify_ok", _per_call_us(ecu.verify, [(ped_on, f) for f in frames]))
        frames = [plant.sign(ped_on, auth) for _ in range(n)]
        add("check_on", _per_call_us(rx_on.check, [(f,) for f in frames]))
        off_frames = [ped_off.encode(ped_vals, (k_off + i) & 0xF) for i in range(n)]
        k_off += n
        add("check_off", _per_call_us(rx_off.check, [(f,) for f in off_frames]))
        # forged: the next frame's freshness byte with a wrong MAC - no candidate verifies
        good = plant.sign(ped_on, auth)
        forged = good[:-MAC_BYTES] + bytes(b ^ 0x5A for b in good[-MAC_BYTES:])
        add("verify_forged", _per_call_us(ecu.verify, [(ped_on, forged)] * n))
        add("decode_on", _per_call_us(cmd_on.decode, [(body,)] * n))
        add("decode_off", _per_call_us(cmd_off.decode, [(cmd_off.encode(cmd_vals, 0),)] * n))
    # The same late in a long session: a forged frame's stale search runs over the MACs of every
    # frame of the session with its FV byte (the longest shipped cycle, 2474 s of a 10 ms message).
    late_plant, late_ecu = session_pair(on)
    for _ in range(247_400):
        late_ecu.verify(ped_on, late_plant.sign(ped_on, auth))
    good = late_plant.sign(ped_on, auth)
    forged = good[:-MAC_BYTES] + bytes(b ^ 0x5A for b in good[-MAC_BYTES:])
    for _ in range(repeats):
        add("verify_forged_late", _per_call_us(late_ecu.verify, [(ped_on, forged)] * n))
    bad = ecu.rejected.get(ped_on.name, {})
    if bad.get("bad_mac", 0) != repeats * n or set(bad) != {"bad_mac"} or rx_on.rejected or rx_off.rejected:
        raise SystemExit(f"bench: the per-frame loops did not verify as meant: {ecu.rejected} {rx_on.rejected} {rx_off.rejected}")
    return {k: med(v) for k, v in res.items()}


def print_per_frame(r: dict[str, float], n: int, repeats: int) -> None:
    cands = (ACCEPT_WINDOW + 255) // 256
    print(f"1. per-frame cost, us/frame (median of {repeats} runs of {n} frames; EM_TorqueCmd sent, VEH_Pedals received)")
    print(f"   {'':44s} {'SecOC (on)':>10s} {'E2E (off)':>10s}")
    print(f"   {'encode (codec; off: incl. counter + CRC)':44s} {r['encode_on']:10.2f} {r['encode_off']:10.2f}")
    print(f"   {'SecOC.sign (FV + CMAC)':44s} {r['sign']:10.2f} {'-':>10s}")
    print(f"   {'  send path: encode + sign / encode':44s} {r['encode_on'] + r['sign']:10.2f} {r['encode_off']:10.2f}")
    print(f"   {'SecOC.verify, genuine frame (1 CMAC)':44s} {r['verify_ok']:10.2f} {'-':>10s}")
    print(f"   {'  E2EReceiver.check (on: length + verify)':44s} {r['check_on']:10.2f} {r['check_off']:10.2f}")
    print(f"   {f'SecOC.verify, forged ({cands} FVs + stale: {cands + 1} CMACs)':44s} {r['verify_forged']:10.2f} {'-':>10s}")
    print(f"   {'  the same after 2474 s of the session':44s} {r['verify_forged_late']:10.2f} {'-':>10s}")
    print(f"   {'decode (codec)':44s} {r['decode_on']:10.2f} {r['decode_off']:10.2f}")
    print(f"   {'the CMAC alone (copy, update 14 B, finalize)':44s} {r['cmac']:10.2f}")
    print(f"   {'  the same with a new CMAC object per frame':44s} {r['cmac_new']:10.2f}")


# -- 2. the ECU's tick -----------------------------------------------------------------------
class _Frame:
    """What the runtime and the port read of a received can.Message."""

    __slots__ = ("arbitration_id", "data")
    is_extended_id = is_error_frame = is_remote_frame = is_fd = False

    def __init__(self, fid: int, data: bytes) -> None:
        self.arbitration_id, self.data = fid, data


class _Queue:
    """One direction of an in-memory bus: send() queues a copy (senders reuse their Message), recv() never blocks."""

    def __init__(self) -> None:
        self.q: deque = deque()

    def send(self, msg, timeout=None) -> None:
        self.q.append(_Frame(msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout=None):
        return self.q.popleft() if self.q else None


class _TimedEM(EnergyManager):
    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.ns: list[tuple[int, int]] = []   # (wall, this thread's CPU time) per step

    def step(self, inp, now):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        out = super().step(inp, now)
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        self.ns.append((t1 - t0, c1 - c0))
        return out


class _Side:
    """One layout: a plant port and an ECU runtime joined by two queues."""

    def __init__(self, codec, cal, strategy: str, secured: bool) -> None:
        plant_sec, ecu_sec = session_pair(codec) if secured else (None, None)
        self.to_ecu, self.to_plant = _Queue(), _Queue()
        self.port = PlantPort(codec, self.to_ecu, plant_sec)
        self.em = _TimedEM(cal, strategy)
        self.rt = EcuRuntime(self.em, codec, self.to_plant, secoc=ecu_sec)
        self.rt._begin_lockstep(True)
        self.ecu_secoc = ecu_sec
        self.tick_ns: list[tuple[int, int]] = []   # (wall, this thread's CPU time) per tick

    def hello(self) -> None:
        self.port.send_sync(HELLO_TICK)
        self._ecu()
        self._plant()

    def _ecu(self) -> tuple[int, int]:
        q, handle = self.to_ecu.q, self.rt.handle_lockstep
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        while q:
            handle(q.popleft())
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        return t1 - t0, c1 - c0

    def _plant(self) -> None:
        q, handle = self.to_plant.q, self.port.handle
        while q:
            handle(q.popleft())

    def tick(self, sens, k: int):
        port = self.port
        port.tick = k
        port.send_frames(sens, k)
        port.send_sync(k)
        self.tick_ns.append(self._ecu())
        self._plant()
        return port.commands_for(k)


class _Twin:
    """run_offline's controller: both layouts every tick (which goes first alternates), the
    plant driven by the authenticated one's commands."""

    name = "secoc-twin"

    def __init__(self, on: _Side, off: _Side) -> None:
        self.on, self.off, self.k = on, off, 0

    def step(self, sens):
        k = self.k
        if k == 0:
            self.on.hello()
            self.off.hello()
        if k & 1:
            cmd = self.on.tick(sens, k)
            self.off.tick(sens, k)
        else:
            self.off.tick(sens, k)
            cmd = self.on.tick(sens, k)
        self.k += 1
        return cmd


def _pcts(a: np.ndarray) -> tuple[float, float, float]:
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def ecu_tick(on, off, cycle_name: str, duration: float, strategy: str, repeats: int) -> dict:
    cal, params, cyc = load_calibration(), load_params(), get_cycle(cycle_name)
    if duration:
        cyc = cyc.truncated(duration)
    rows: dict[str, list[tuple[float, float, float]]] = {}
    ticks = 0
    for _ in range(repeats):
        a, b = _drive(on, off, cal, params, cyc, strategy)
        for side, name in ((a, "on"), (b, "off")):
            tick_us = np.array(side.tick_ns[WARMUP_TICKS:]) / 1e3
            step_us = np.array(side.em.ns[WARMUP_TICKS:]) / 1e3
            if tick_us.shape != step_us.shape:
                raise SystemExit(f"bench: {name}: {len(tick_us)} ticks but {len(step_us)} steps")
            for i, clock in enumerate(("wall", "cpu")):
                rows.setdefault(f"{name}_tick_{clock}", []).append(_pcts(tick_us[:, i]))
                rows.setdefault(f"{name}_step_{clock}", []).append(_pcts(step_us[:, i]))
                rows.setdefault(f"{name}_frames_{clock}", []).append(_pcts(tick_us[:, i] - step_us[:, i]))
            ticks = len(side.tick_ns)
    out = {k: tuple(med(r[i] for r in v) for i in range(3)) for k, v in rows.items()}
    out["ticks"] = ticks
    out["cycle"] = cyc.name
    # The MAC's cost per frame inside the tick: one more drive, the on ECU's SecOC timed call by call
    # (apart from the drives above: the timers would add to the on side's tick alone).
    seconds = min(duration or 60.0, 60.0)
    timed: dict[str, list[int]] = {"sign": [], "verify": [], "cmac": []}
    _drive(on, off, cal, params, cyc.truncated(seconds), strategy, timed)
    skip = WARMUP_TICKS * 3   # about the warm-up ticks' calls (2 signatures, 3 verifications a tick)
    out["in_tick"] = {k: (len(v) / (seconds * 100), *_pcts(np.array(v[skip:]) / 1e3)[:2]) for k, v in timed.items()}
    out["in_tick_s"] = seconds
    empty = _Timer(lambda: None, [])
    out["timer_us"] = med(_per_call_us(empty, [()] * 20000) - _per_call_us(empty.fn, [()] * 20000) for _ in range(5))
    return out


class _Timer:
    """Wraps a callable: the ns of every call appended to a list."""

    __slots__ = ("fn", "ns")

    def __init__(self, fn, ns: list) -> None:
        self.fn, self.ns = fn, ns

    def __call__(self, *a, **kw):
        t0 = time.perf_counter_ns()
        r = self.fn(*a, **kw)
        self.ns.append(time.perf_counter_ns() - t0)
        return r


class _TimedCmac:
    __slots__ = ("tag",)

    def __init__(self, mac, ns: list) -> None:
        self.tag = _Timer(mac.tag, ns)


def _drive(on, off, cal, params, cyc, strategy: str, timed: dict | None = None) -> tuple[_Side, _Side]:
    """One drive, both ECUs interleaved; checks that neither rejected a frame. ``timed``: the on
    ECU's SecOC.sign/verify and its CMACs timed per call into timed["sign"/"verify"/"cmac"]."""
    a, b = _Side(on, cal, strategy, True), _Side(off, cal, strategy, False)
    if timed is not None:
        sec = a.ecu_secoc
        sec.sign, sec.verify = _Timer(sec.sign, timed["sign"]), _Timer(sec.verify, timed["verify"])
        sec._mac = {node: _TimedCmac(mac, timed["cmac"]) for node, mac in sec._mac.items()}
    with quiet_interpreter():
        run_offline(cyc, lambda plant: _Twin(a, b), params, PlantOptions(), record=False)
    gc.collect()
    for side, name in ((a, "on"), (b, "off")):
        s = side.rt.summary
        bad = side.ecu_secoc.totals() if side.ecu_secoc else {}
        if s.rejected_sync or any(bad.values()) or side.rt.assembler.supervisor.counts() or s.gaps or s.duplicates:
            raise SystemExit(f"bench: the {name} ECU rejected frames: sync {s.rejected_sync}, {bad}, "
                             f"{side.rt.assembler.supervisor.counts()}")
    return a, b


def ecu_macs_per_tick(codec) -> tuple[float, float]:
    """(verifications, signatures) the ECU does per 10 ms tick: its secured inputs and outputs by rate."""
    ver = sig = 0.0
    for m in codec.messages:
        if not m.secured:
            continue
        rate = 10.0 / m.cycle_time_ms if m.cycle_time_ms else 1.0
        if "EM" in m.senders:
            sig += rate
        else:
            ver += rate
    return ver, sig


def print_ecu_tick(r: dict, pf: dict, on, repeats: int, duration: float) -> None:
    n = r["ticks"] - WARMUP_TICKS
    print(f"2. the ECU's 10 ms tick, on vs off interleaved tick by tick, {r['cycle']} first {duration:g} s "
          f"({n} ticks after {WARMUP_TICKS} warm-up; median of {repeats} repeats' figures), us")
    print(f"   {'':32s} {'wall p50':>8s} {'p99':>7s} {'max':>8s}   {'CPU p50':>7s} {'p99':>7s} {'max':>7s}")
    for part, what in (("tick", "tick (frames in, step, out)"), ("step", "em.step alone"),
                       ("frames", "frames = tick - em.step")):
        for side in ("on", "off"):
            w, c = r[f"{side}_{part}_wall"], r[f"{side}_{part}_cpu"]
            print(f"   {what + ' ' + side:32s} {w[0]:8.1f} {w[1]:7.1f} {w[2]:8.1f}   {c[0]:7.1f} {c[1]:7.1f} {c[2]:7.1f}")
    ver, sig = ecu_macs_per_tick(on)
    predicted = ver * (pf["check_on"] - pf["check_off"]) + sig * (pf["encode_on"] + pf["sign"] - pf["encode_off"])
    for clock in ("wall", "cpu"):
        a, b = r[f"on_tick_{clock}"], r[f"off_tick_{clock}"]
        print(f"   authentication adds ({clock}) {a[0] - b[0]:+.1f} us at p50 ({a[0] / b[0]:.2f}x), {a[1] - b[1]:+.1f} us at "
              f"p99 ({a[1] / b[1]:.2f}x)")
    print(f"   from 1. (measured at another moment of this shared machine): {ver:g} verifications + {sig:g} signatures "
          f"a tick instead of E2E = {predicted:+.1f} us")
    it = r["in_tick"]
    print(f"   the MAC's cost inside the tick (one more {r['in_tick_s']:g} s drive, the on ECU's SecOC timed per call), us: "
          + ", ".join(f"{k} p50 {v[1]:.1f} p99 {v[2]:.1f} ({v[0]:.1f}/tick)" for k, v in it.items()))
    print(f"   = {it['sign'][0] * it['sign'][1] + it['verify'][0] * it['verify'][1]:.1f} us a tick at p50, of which the "
          f"CMACs {it['cmac'][0] * it['cmac'][1]:.1f} us (1.: sign {pf['sign']:.1f}, verify {pf['verify_ok']:.1f}, "
          f"CMAC {pf['cmac']:.1f} per frame in a hot loop; a timer adds {r['timer_us']:.1f} us a call, sign and verify "
          "hold their CMAC's timer too)")
    w, c = r["on_tick_wall"][1], r["on_tick_cpu"][1]
    verdict = "holds" if w < TICK_TARGET_US else ("holds in CPU time only" if c < TICK_TARGET_US else "MISSED")
    print(f"   target: tick p99 < {TICK_TARGET_US:g} us: on {w:.1f} us wall, {c:.1f} us CPU -> {verdict} "
          f"(off {r['off_tick_wall'][1]:.1f} / {r['off_tick_cpu'][1]:.1f}; em.step alone on {r['on_step_wall'][1]:.1f} / "
          f"{r['on_step_cpu'][1]:.1f})")


# -- 3. bus load -----------------------------------------------------------------------------
def load_of(codec, bitrate: int) -> tuple[float, float, dict]:
    """(worst-case stuffing %, no stuffing %, per message (DLC, cycle, %)) from the DBC."""
    per, total, bare = {}, 0.0, 0.0
    for m in codec.messages:
        if not m.cycle_time_ms:
            per[m.name] = (m.length, 0, 0.0)
            continue
        rate = 1000.0 / m.cycle_time_ms
        load = frame_bits(m.length) * rate / bitrate * 100
        per[m.name] = (m.length, m.cycle_time_ms, load)
        total += load
        bare += (47 + 8 * m.length) * rate / bitrate * 100
    return total, bare, per


def print_bus_load(on, off, bitrate: int) -> None:
    t_on, b_on, p_on = load_of(on, bitrate)
    t_off, b_off, p_off = load_of(off, bitrate)
    print(f"3. bus load at {bitrate // 1000} kbit/s from the DBCs (classic CAN, 11-bit ids, worst-case bit stuffing)")
    print(f"   {'message':14s} {'cycle ms':>8s} {'DLC off':>7s} {'DLC on':>6s} {'% off':>6s} {'% on':>6s}")
    for name in sorted(set(p_on) | set(p_off), key=lambda n: (on.by_name.get(n) or off.by_name.get(n)).frame_id):
        lo, cyc_o, lo_pct = p_off.get(name, (None, 0, 0.0))
        ln, cyc_n, ln_pct = p_on.get(name, (None, 0, 0.0))
        cyc = cyc_n or cyc_o
        if lo == ln and lo_pct == ln_pct:
            continue
        note = "" if cyc else "  (handshake: 3 frames at a session's start)"
        print(f"   {name:14s} {cyc or '-':>8} {lo if lo is not None else '-':>7} {ln if ln is not None else '-':>6} "
              f"{lo_pct:6.2f} {ln_pct:6.2f}{note}")
    same = [n for n in p_on if n in p_off and p_on[n] == p_off[n]]
    print(f"   ({len(same)} messages unchanged: {sum(p_on[n][2] for n in same):.2f} %)")
    print(f"   total: off {t_off:.1f} %, on {t_on:.1f} % ({t_on - t_off:+.1f} points; without stuffing {b_off:.1f} -> "
          f"{b_on:.1f} %); target <= {LOAD_TARGET_PCT:g} %: {'holds' if t_on <= LOAD_TARGET_PCT else 'MISSED'}")


def recorded_load(codec, by_id: dict, seconds: float, bitrate: int) -> float:
    bits = sum(n * frame_bits(codec.by_id[int(k, 16)].length) for k, n in by_id.items())
    return bits / seconds / bitrate * 100


# -- 4. two-process lock-step ----------------------------------------------------------------
def lockstep_run(seg: float, cycle: str, strategy: str, dbc: Path | None, log: Path) -> dict:
    argv = [sys.executable, "-m", "vehicle_sim.commands", "run", "--cycle", cycle, "--duration", f"{seg:g}",
            "--strategy", strategy, "-i", "udp_multicast", "-c", UDP_GROUP, "--log", str(log), "--overwrite", "--json"]
    if dbc is not None:
        argv += ["--dbc", str(dbc)]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    ru0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    p = subprocess.run(["unshare", "-n", "sh", "-c", f"{NETNS_SETUP} && exec {shlex.join(argv)}"], capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=1800)
    elapsed, ru1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench: opener run ({'off' if dbc else 'on'}) failed: {p.stderr.strip().splitlines()[-1:]}")
    r = json.loads(p.stdout)
    r["process_s"] = elapsed
    r["cpu_s"] = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)   # every process of the run, start-up too
    return r


def lockstep(on, off, seg: float, segments: int, cycle: str, strategy: str, bitrate: int) -> None:
    if os.geteuid() != 0 or not shutil.which("unshare"):
        print("4. two-process lock-step: skipped (a private network namespace needs root and unshare)")
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench-secoc-"))
    ticks = int(round(seg * 100)) + 1
    runs: dict[str, list[dict]] = {"on": [], "off": []}
    try:
        for i in range(segments):
            for name in (("on", "off") if i % 2 == 0 else ("off", "on")):
                runs[name].append(lockstep_run(seg, cycle, strategy, OFF_DBC if name == "off" else None,
                                               tmp / f"{name}{i}.mcap"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"4. two-process lock-step, udp_multicast in a private network namespace, recording on, {cycle} first "
          f"{seg:g} s ({ticks} ticks), {segments} runs each way alternating (load average {os.getloadavg()[0]:.2f})")
    fig, cpu = {}, {}
    for name in ("on", "off"):
        rs = runs[name]
        walls = [r["wall_s"] for r in rs]
        procs = [r["process_s"] for r in rs]
        fig[name] = med(walls)
        cpu[name] = med(r["cpu_s"] for r in rs)
        retries = sum(r.get("lockstep_retries", 0) for r in rs)
        sec = [r.get("ecu_secoc") for r in rs]
        if (name == "on") != all(x is not None and x["sessions"] >= 1 and not x["rejected"] for x in sec):
            raise SystemExit(f"bench: the {name} runs' ECU SecOC is not as meant: {sec}")
        print(f"   {name:3s}: drive wall s {' '.join(f'{w:.2f}' for w in walls)} -> median {med(walls):.2f} s = "
              f"{seg / med(walls):.2f} simulated s per wall s ({ticks / med(walls):.0f} ticks/s); whole command "
              f"{med(procs):.1f} s, CPU {cpu[name]:.1f} s (all its processes, start-up included); retries {retries}")
    pairs = [a["wall_s"] / b["wall_s"] for a, b in zip(runs["on"], runs["off"])]
    print(f"   authentication: rate x{fig['off'] / fig['on']:.3f} (drive wall time on/off {fig['on'] / fig['off']:.3f}; "
          f"per pair {' '.join(f'{p:.3f}' for p in pairs)}, median {med(pairs):.3f}); CPU time on/off "
          f"{cpu['on'] / cpu['off']:.3f}")
    sim_s = ticks * 0.01
    for name, codec in (("on", on), ("off", off)):
        r = runs[name][0]
        sent = {}
        for k, n in (*r["plant_tx_by_id"].items(), *r["ecu_tx_by_id"].items()):
            sent[k] = sent.get(k, 0) + n
        print(f"   (3. cross-check) {name}: over {sim_s:.2f} simulated s the nodes sent {sum(sent.values())} frames = "
              f"{recorded_load(codec, sent, sim_s, bitrate):.1f} % at {bitrate // 1000} kbit/s; the recorded log holds "
              f"{r['recorded_frames']} = {recorded_load(codec, r['recorded_by_id'], sim_s, bitrate):.1f} %")


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycle", default="ftp75")
    ap.add_argument("--strategy", default="BM13")
    ap.add_argument("--duration", type=float, default=300.0, help="2.: seconds of the cycle driven per repeat")
    ap.add_argument("--repeats", type=int, default=3, help="2.: drives")
    ap.add_argument("--frames", type=int, default=2000, help="1.: frames per timed loop")
    ap.add_argument("--micro-repeats", type=int, default=41,
                    help="1.: timed loops per operation (short loops, many: every operation sees the machine's noise alike)")
    ap.add_argument("--segment", type=float, default=60.0, help="4.: seconds of the cycle per two-process run")
    ap.add_argument("--segments", type=int, default=3, help="4.: runs each way")
    ap.add_argument("--bitrate", type=int, default=500_000)
    ap.add_argument("--no-lockstep", action="store_true", help="skip 4.")
    ap.add_argument("--quick", action="store_true", help="fewer and shorter repeats (a smoke run, not figures)")
    a = ap.parse_args()
    if a.quick:
        a.duration, a.repeats, a.frames, a.micro_repeats, a.segment, a.segments = 60.0, 1, 1000, 5, 10.0, 1
    on, _ = load_rig_codec(None)
    off, _ = load_rig_codec(OFF_DBC)
    if not on.secured or off.secured:
        raise SystemExit("bench: expected dbc/opener.dbc authenticated and opener_e2e_only.dbc not")
    print(f"SecOC cost: on = dbc/opener.dbc (SecOC profile 1), off = {OFF_DBC.relative_to(ROOT)} (E2E only); "
          f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    pf = per_frame(on, off, a.frames, a.micro_repeats)
    print_per_frame(pf, a.frames, a.micro_repeats)
    r = ecu_tick(on, off, a.cycle, a.duration, a.strategy, a.repeats)
    print_ecu_tick(r, pf, on, a.repeats, a.duration)
    print_bus_load(on, off, a.bitrate)
    if not a.no_lockstep:
        lockstep(on, off, a.segment, a.segments, a.cycle, a.strategy, a.bitrate)
    print(f"load average at the end {os.getloadavg()[0]:.2f}; this process's peak RSS "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
