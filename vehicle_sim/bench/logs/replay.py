"""`opener replay`: feed a recorded log's plant frames into the energy manager.

Lock-step (default, in-process): the log's ``SIM_Sync`` frames mark the ticks.
Every plant frame before sync k goes into a fresh ECU, the ECU steps once on
sync k, and its frames are compared with the ECU frames recorded for tick k
(those between sync k and ack k): byte for byte first; where bytes differ, the
decoded signals name the first difference. ``HELLO`` syncs start a new run,
retried syncs are skipped, as the live ECU does. A run calibrated over XCP
(``opener run --xcp``) logged every change of the ECU's calibration in
``/xcp/calibration``; the replay's ECU gets each at its tick, before that
tick's step, through the same memory image (``firmware_py.xcp.slave``), so the
comparison stays byte for byte. The XCP frames themselves are no input of a
step and no output of one: they are left out on both sides.

Real time (``--realtime``, over a bus): the plant's frames, syncs included, are
sent at their recorded times (absolute schedule t0 + Δt_recorded / speed, so no
drift accumulates) to whatever ECU listens - a lock-step log at its tick times
(k x 10 ms), since its receive times only say how fast the recording ran - and
an ECU in lock-step mode answers tick by tick; its frames are compared the same
way (the frames before its EM_Ack(k) answer tick k).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import can
import orjson

from dbc.bus.keys import load_keys
from dbc.codec import XCP_MESSAGES, default_codec
from dbc.common.rate import sleep_until
from dbc.common.units import TICK_S
from dbc.lockstep import HELLO_TICK as HELLO
from dbc.lockstep import read_ack, sync_data
from dbc.secoc import SecOC
from dbc.secoc_log import LogSessions
from firmware_py.can_io import InputAssembler, OutputEncoder
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.runtime import supervision_signals
from firmware_py.xcp.image import Layout
from firmware_py.xcp.slave import XcpSlave, ecu_slave
from vehicle_sim.bench.logs.authenticity import LogAuthenticity
from vehicle_sim.bench.logs.losses import CounterGaps
from vehicle_sim.bench.logs.mcap_reader import LogError, ReadReport, iter_messages, read_metadata
from vehicle_sim.bench.logs.mcap_schema import CALIBRATION_TOPIC
from vehicle_sim.bench.logs.ticks import MAX_GAP_S, MAX_RUN_S, Completeness, TickClock, completeness, split_ticks


@dataclass
class Comparison:
    ticks: int = 0
    compared: int = 0
    identical: int = 0
    differing: int = 0
    missing: int = 0          # recorded ECU frames the replay did not produce (or the reverse)
    first: str | None = None
    truncated: str | None = None
    notes: list = field(default_factory=list)   # warnings: frames skipped, a schedule cut
    completeness: Completeness | None = None    # what the log lacks (None: not looked at)
    left_out: dict = field(default_factory=dict)   # frames of the log that are no input or output of a step, by kind

    @property
    def incomplete(self) -> bool:
        return self.completeness is not None and self.completeness.incomplete

    @property
    def ok(self) -> bool:
        return self.differing == 0 and self.missing == 0 and self.compared > 0 and not self.incomplete

    @property
    def result(self) -> str:
        c = self.completeness   # (self.incomplete, with c narrowed)
        if c is not None and c.incomplete:
            return f"INCOMPLETE LOG ({c.tick_count} ticks with missing frames)"
        return "identical" if self.ok else "MISMATCH"


LEFT_OUT = {"ack": "EM_Ack (the tick's acknowledgement)", "hs": "freshness handshake", "xcp": "XCP",
            "not_matrix": "not of the matrix (extended, error, remote, FD)", "sync_retry": "retried syncs",
            "sync_hello": "HELLO syncs", "sync_stop": "STOP syncs", "ack_unmatched": "acks outside a tick (HELLO, STOP, repeated)",
            "ecu_outside_tick": "ECU frames outside a tick",
            "foreign": "frames on the ECU's ids beyond what it sends a tick (another node's: the log shows one)",
            "sync_implausible": "syncs a minute or more from the run's ticks (forged or damaged)",
            "sync_forged": "syncs that do not verify (forged or replayed)"}


def _first_difference(codec, tick: int, fid: int, got: bytes, want: bytes) -> str:
    m = codec.by_id.get(fid)
    if m is None:
        return f"tick {tick}: frame 0x{fid:x} differs ({got.hex()} vs recorded {want.hex()})"
    a, b = m.decode(got), m.decode(want)
    diffs = [k for k in a if not (a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]))]
    sig = ", ".join(f"{k} {a[k]:g} (recorded {b[k]:g})" for k in diffs[:3]) or "bytes only"
    return f"tick {tick} ({tick * TICK_S:.2f} s): {m.name} differs: {sig}"


def compare_tick(codec, cmp: Comparison, tick: int, produced: list, recorded: list, third_node: bool = False,
                 matched: list | None = None) -> None:
    """The replay's frames of one tick against the recording's on the ECU's ids.

    The bus is shared: a babbling or copying node's frames on the ECU's ids are in the
    recording too. A produced frame is matched with an identical recorded one first, else
    with the first that passes the matrix's own check (length, E2E CRC). Where the log shows
    a ``third_node`` (frames its receivers refused), a recorded frame left over is another
    node's: the ECU sends each of its ids at most once a tick, on the schedule its replay
    keeps, and never a frame that fails the check; such frames are left out and counted
    (``left_out["foreign"]``). Without one, every frame on the ECU's ids is the ECU's.
    ``matched``: given, gets the recorded frames the replay reproduced, (id, data)."""
    cmp.ticks += 1
    by_id: dict[int, list[bytes]] = {}
    for fid, data in recorded:
        by_id.setdefault(fid, []).append(bytes(data))
    for fid, data in produced:
        data = bytes(data)
        lst = by_id.get(fid)
        if not lst:
            cmp.missing += 1
            if cmp.first is None:
                cmp.first = f"tick {tick}: the replay sent 0x{fid:x}, the recording has none"
            continue
        cmp.compared += 1
        if data in lst:
            lst.remove(data)
            cmp.identical += 1
            if matched is not None:
                matched.append((fid, data))
            continue
        m = codec.by_id.get(fid)
        # the recorded frame this one stands for: the first that checks (a babbler's rarely does)
        j = next((i for i, d in enumerate(lst) if m is None or m.check(d) is None), 0)
        want = lst.pop(j)
        cmp.differing += 1
        if cmp.first is None:
            cmp.first = _first_difference(codec, tick, fid, data, want)
    for fid, rest in by_id.items():
        if rest and third_node:
            cmp.left_out["foreign"] = cmp.left_out.get("foreign", 0) + len(rest)
            continue
        for _ in rest:
            cmp.missing += 1
            if cmp.first is None:
                cmp.first = f"tick {tick}: the recording has 0x{fid:x}, the replay sent none"


PROGRESS_TICKS = 50  # on_progress every 0.5 s of the log's simulated time


def replay_lockstep(path: str | Path, strategy: str | None = None, ecu_path=None, map_path=None,
                    keys=None, on_progress=None) -> tuple[Comparison, dict]:
    """In-process lock-step replay into a fresh EnergyManager. An authenticated log: the ECU's
    freshness sessions come from the log's handshakes (dbc.secoc_log.LogSessions), so it verifies
    the plant's frames and signs its own as the recorded ECU did; ``keys``: a dbc.secoc.KeySet
    (default: the development keys). ``on_progress(t_sim_s, total_s)``: as the ticks are stepped."""
    meta = read_metadata(path)
    strategy = strategy or meta.get("strategy", "")[:64] or None  # a longer name is no strategy (and no 1 MB error line)
    cal = load_calibration(ecu_path, map_path)
    design = cal.design(strategy)
    codec = default_codec()
    writes = calibration_writes(path)
    _check_writes(path, writes, cal, design.name)   # a bad record is refused before any work
    rep = ReadReport()
    gaps, clock = CounterGaps(codec), TickClock()
    tally: Counter[str] = Counter()
    auth = LogAuthenticity(codec, keys)
    ticks = split_ticks(path, rep, clock, gaps=gaps, tally=tally, auth=auth)
    # A third node on the bus (a babbler, a forger, a copier): frames the log's receivers refused.
    # Only then can a frame on the ECU's ids be another's; without one, every such frame is the ECU's.
    third_node = sum(auth.refused.values()) > 0
    cmp = Comparison()
    cmp.completeness = completeness(path, gaps, clock, meta)
    cmp.left_out = {k: tally[k] for k in LEFT_OUT if tally[k]}
    sup = cal.ecu.supervision
    em = EnergyManager(cal, design.name)
    secoc = SecOC(codec, keys or load_keys(), "ecu") if codec.secured else None
    sessions = LogSessions(secoc) if secoc is not None else None
    asm, enc = InputAssembler(codec, sup, secoc), OutputEncoder(codec, secoc)
    xcp = _replay_slave(em, asm) if writes else None
    w = 0
    previous: dict = {}   # the runtime statistics taken last (_recorded_extra)
    total_s = len(ticks) * TICK_S
    for i, tf in enumerate(ticks):
        if on_progress is not None and i % PROGRESS_TICKS == 0:
            on_progress(i * TICK_S, total_s)
        if sessions is not None:
            for fid, data in tf.handshake:
                sessions.on_frame(fid, data, tf.tick * TICK_S)   # the clock its ECU verifies with
        if tf.new_run:
            previous = {}
            em = EnergyManager(cal, design.name)
            asm, enc = InputAssembler(codec, sup, secoc), OutputEncoder(codec, secoc)
            xcp = _replay_slave(em, asm) if writes else None
        now = tf.tick * TICK_S  # frames of tick k reach the live ECU before its step at k x 10 ms
        for fid, data in tf.inputs:
            if asm.accepts(fid) and not asm.hold(fid, data):   # E2E-only ones judged with their tick's, as live
                asm.update(fid, data, now)
        asm.take_tick(tf.tick, now)
        # The log's calibration changes up to this tick (in log order: a run's come before the next
        # run's), onto the image, applied whole before the step as the live ECU did.
        while xcp is not None and w < len(writes) and writes[w][0] <= tf.tick:   # (xcp: made wherever there are writes)
            _, address, data, symbol = writes[w]
            try:
                xcp.inject(address, data)
            except ValueError as exc:
                raise LogError(f"{path}: /xcp/calibration at tick {writes[w][0]} ({symbol}): {exc}") from None
            w += 1
        if xcp is not None:
            xcp.apply_pending(tf.tick)
        out = em.step(asm.inputs(now), now)
        # Runtime statistics (validity, overruns, timing) come from the live process, not the step:
        # take the recorded values so only what the ECU computes is compared.
        extra = supervision_signals(asm, tf.tick)
        extra.update(_recorded_extra(codec, tf.ecu, previous, third_node))
        produced = enc.frames(out, extra, tf.tick)
        if tf.acked:  # a tick cut off by a truncated file has no complete answer to compare with
            matched: list | None = [] if third_node else None
            compare_tick(codec, cmp, tf.tick, produced, tf.ecu, third_node, matched)
            if matched:   # (only another node's frames make candidates to choose among)
                _recorded_extra(codec, matched, previous, third_node, into=previous)   # the ECU's, as reproduced
        elif tf.ecu:
            cmp.left_out["unacked"] = cmp.left_out.get("unacked", 0) + len(tf.ecu)
    if rep.truncated:
        cmp.truncated = rep.where
    if rep.rejected:
        cmp.notes.append(rep.rejected_text())
    if secoc is not None and secoc.sessions == 0 and any(tf.handshake for tf in ticks):
        cmp.notes.append(f"its freshness handshakes do not verify with {secoc.keys.describe()}: recorded with "
                         "other keys? (give them with --keys FILE)")
    if w < len(writes):
        cmp.notes.append(f"{len(writes) - w} calibration changes of /xcp/calibration are after the log's last tick")
    return cmp, {**meta, "strategy": design.name, "ticks_in_log": len(ticks), "calibration_writes": len(writes)}


MAX_CALIBRATION_WRITES = 1_000_000
"""Changes a log's /xcp/calibration may hold: a whole split table written element by element is
3485; a million is far past any session, and bounds what a hostile log makes the replay hold."""


def calibration_writes(path) -> list[tuple[int, int, bytes, str]]:
    """(tick, address, bytes, symbol) of every calibration change the log holds, in log order.
    A record that is not one (fields missing, of the wrong type, or out of range) is a bad log."""
    out: list[tuple[int, int, bytes, str]] = []
    for _, _, data in iter_messages(path, {CALIBRATION_TOPIC}):
        if len(out) >= MAX_CALIBRATION_WRITES:
            raise LogError(f"{path}: /xcp/calibration holds more than {MAX_CALIBRATION_WRITES} changes")
        try:
            rec = orjson.loads(data)
            tick, address, hexdata = rec["tick"], rec["address"], rec["data"]
            symbol = str(rec.get("symbol", ""))[:80]
            ok = (type(tick) is int and 0 <= tick < HELLO and type(address) is int and 0 <= address < 1 << 32
                  and isinstance(hexdata, str) and 0 < len(hexdata) <= 16)
            raw = bytes.fromhex(hexdata) if ok else b""
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError):
            ok = False
        if not ok or not raw:
            raise LogError(f"{path}: /xcp/calibration: record {len(out) + 1} is not a calibration change "
                           "(tick, address, data)")
        out.append((tick, address, raw, symbol))
    return out


def _check_writes(path, writes: list, cal, design: str) -> None:
    """Every record, in order, onto a scratch image: one that is no change of it is a bad log (LogError)."""
    if not writes:
        return
    scratch = XcpSlave(Layout(cal, design), None)
    for tick, address, data, symbol in writes:
        try:
            scratch.inject(address, data)
        except ValueError as exc:
            raise LogError(f"{path}: /xcp/calibration at tick {tick} ({symbol}): {exc}") from None


def _replay_slave(em, asm) -> XcpSlave:
    x = ecu_slave(em)
    assert x.binding is not None  # ecu_slave binds its slave to em
    x.binding.supervisor = asm.supervisor
    return x


_RUNTIME_SIGNALS = ("overruns", "lateness_p50_us", "lateness_p99_us", "lateness_max_us",
                    "step_time_p99_us")  # process statistics, not computed from the frames
_AUTH_DIAG = "EM_AuthDiag"
"""With a third node on the bus, the ECU's counts of refused frames are what reached it and when
(its acceptance filters, its MAC budget per tick, frames before its session), which the log -
the recorder's view of the bus - cannot give again: taken from the recording then, like the
runtime statistics. Without one they are computed, and compared."""


def _recorded_extra(codec, frames, previous: dict, third_node: bool, into: dict | None = None) -> dict:
    """The runtime statistics of the tick's recorded ECU frames (and EM_AuthDiag's counts with a third
    node). Where a third node put frames on the same id, the frame nearest the ECU's last reproduced
    values (zero before the first) is the ECU's: its percentiles move little from one report to the
    next, and its counts only forward (EM_AuthDiag's, modulo 256), a forger's random bytes anywhere.
    ``previous``: the values of the ECU's last reproduced frames (``into=previous`` keeps them)."""
    best: dict[int, tuple[float, dict]] = {}
    for fid, data in frames:
        m = codec.by_id.get(fid)
        if m is None:
            continue
        counts = third_node and m.name == _AUTH_DIAG
        names = m.signal_names if counts else [k for k in _RUNTIME_SIGNALS if k in m.signal_names]
        if not names or m.check(data) is not None:
            continue
        d = m.decode(data)
        got = {k: d[k] for k in names}
        if counts:
            far = sum((v - previous.get(k, 0)) % 256 for k, v in got.items())
        else:
            far = sum(abs(v - previous.get(k, 0)) for k, v in got.items())
        if fid not in best or far < best[fid][0]:
            best[fid] = (far, got)
    extra: dict = {}
    for _, got in best.values():
        extra.update(got)
    if into is not None:
        into.update(extra)
    return extra


HANDSHAKE_WAIT_S = 5.0  # real time: how long the replayer waits for the ECU to answer its session request


def replay_realtime(path: str | Path, bus, speed: float = 1.0, stop: threading.Event | None = None,
                    collect_s: float = 1.0, live=None, bus_name: str = "can0", keys=None,
                    on_progress=None) -> tuple[Comparison, dict]:
    """Send the plant's frames paced by their recorded times; compare the ECU's answers per tick.
    ``live``: a ``live.LiveView`` that gets the frames sent (at their send time) and the ECU's frames
    received (at their receive time) as a recorder on ``bus_name`` would write them.

    An authenticated log: the replayer is the plant to the ECU on the bus, so it sets up a new
    freshness session with it (the recorded one was the recorded ECU's) and signs the recorded
    plant frames again; the ECU's authenticated frames are verified and compared by their
    signals' bytes (their freshness and MAC belong to the new session). ``on_progress(t_s, total_s)``:
    the log's seconds sent, once a tick."""
    codec = default_codec()
    plant = SecOC(codec, keys or load_keys(), "plant") if codec.secured else None
    if live is not None:
        live.add_bus(codec, bus_name)
    rep = ReadReport()
    gaps, clock = CounterGaps(codec), TickClock()
    tally: Counter[str] = Counter()
    auth = LogAuthenticity(codec, keys)
    ticks = split_ticks(path, rep, clock, gaps=gaps, tally=tally, auth=auth)
    sync = codec["SIM_Sync"]
    ecu_ids = {m.frame_id for m in codec.messages if "EM" in m.senders and m.name not in XCP_MESSAGES}
    ack_id = codec["EM_Ack"].frame_id
    received: dict[int, list] = {}
    done = threading.Event()

    def listen() -> None:
        # The ECU's frames before its EM_Ack(k) are its answer to tick k: no timing guesswork.
        pending: list = []
        while not done.is_set():
            msg = bus.recv(timeout=0.1)
            if msg is None:
                continue
            fid = msg.arbitration_id
            if live is not None and fid in ecu_ids:
                live.frame(int(msg.timestamp * 1e9), fid, bytes(msg.data), msg.is_extended_id, msg.is_error_frame,
                           msg.is_fd, msg.is_remote_frame)
            m = codec.by_id.get(fid)
            if (plant is not None and m is not None and m.handshake and plant.own_sync is not None
                    and fid != plant.own_sync.frame_id):
                for f, d in plant.on_sync(bytes(msg.data)):
                    bus.send(can.Message(arbitration_id=f, data=d, is_extended_id=False))
                continue
            if fid == ack_id:
                ack = read_ack(codec, bytes(msg.data))
                if ack is not None and ack[0] != HELLO:
                    received[ack[0]] = pending
                pending = []
            elif fid in ecu_ids:
                data = bytes(msg.data)
                if plant is not None and m is not None and m.secured:   # (m: every id of ecu_ids is the codec's)
                    data = _authentic(m, data) if plant.verify(m, data) is None else data
                pending.append((fid, data))

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    if plant is not None:
        own_sync = plant.own_sync
        assert own_sync is not None  # SecOC refuses a DBC that authenticates without each node's handshake (DbcError)
        bus.send(can.Message(arbitration_id=own_sync.frame_id, data=plant.start()[1], is_extended_id=False))
        t_hs = time.monotonic() + HANDSHAKE_WAIT_S
        while plant.session is None and time.monotonic() < t_hs and not (stop is not None and stop.is_set()):
            time.sleep(0.01)
        if plant.session is None:
            cmp_note = f"no ECU answered the freshness-session request within {HANDSHAKE_WAIT_S:g} s"
        else:
            cmp_note = ""
    # A lock-step log's receive times say how fast the recording machine was, not
    # vehicle time: pace it by its ticks (k x 10 ms). A real-time log by its times.
    lockstep_log = read_metadata(path).get("mode", "lockstep") == "lockstep"
    if lockstep_log:
        for tf in ticks:
            base = tf.tick * 10_000_000
            tf.input_times = [base - 1000 * (len(tf.inputs) - i) for i in range(len(tf.inputs))]
            tf.t_ns = base
    t_rec0 = ticks[0].input_times[0] if ticks and ticks[0].input_times else (ticks[0].t_ns if ticks else 0)
    cmp = Comparison()
    cmp.completeness = completeness(path, gaps, clock, read_metadata(path))
    cmp.left_out = {k: tally[k] for k in LEFT_OUT if tally[k]}
    if plant is not None and cmp_note:
        cmp.notes.append(cmp_note)
    ticks = _schedulable(ticks, t_rec0, cmp.notes)

    def send(fid: int, data: bytes) -> None:
        m = codec.by_id.get(fid)
        if plant is not None and m is not None and m.secured:
            data = plant.sign(m, data)  # the recorded signals, this session's freshness and MAC
        bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        if live is not None:
            live.frame(time.time_ns(), fid, data)

    t0 = time.monotonic() + 0.2
    send(sync.frame_id, sync_data(codec, HELLO))  # (send signs it where the matrix authenticates it)
    unsendable = 0
    total_s = (ticks[-1].t_ns - t_rec0) / 1e9 if ticks else 0.0
    for tf in ticks:
        if stop is not None and stop.is_set():
            break
        if on_progress is not None:
            on_progress((tf.t_ns - t_rec0) / 1e9, total_s)
        for (fid, data), t in zip(tf.inputs, tf.input_times):
            if fid > 0x7FF or len(data) > 8:
                unsendable += 1  # not a classic 11-bit frame: no plant frame, and a classic bus refuses it
                continue
            sleep_until(t0 + (t - t_rec0) / 1e9 / speed)
            send(fid, data)
        sleep_until(t0 + (tf.t_ns - t_rec0) / 1e9 / speed)
        send(sync.frame_id, sync_data(codec, tf.tick))
    # The ECU's answer to the last tick, or collect_s at most (an ECU that fell behind catches up).
    t_end = time.monotonic() + collect_s
    while ticks and ticks[-1].tick not in received and time.monotonic() < t_end:
        time.sleep(0.01)
    done.set()
    th.join(timeout=2)
    if unsendable:
        cmp.notes.append(f"{unsendable} recorded frames not sent (an id over 0x7FF or more than 8 bytes)")
    if rep.rejected:
        cmp.notes.append(rep.rejected_text())
    for tf in ticks:
        got = received.get(tf.tick, [])
        rec_extra_ids = {m.frame_id for m in codec.messages if any(s in m.signal_names for s in _RUNTIME_SIGNALS)}
        recorded = [(f, _authentic(codec.by_id[f], d) if plant is not None and f in codec.by_id and codec.by_id[f].secured
                     else d) for f, d in tf.ecu if f not in rec_extra_ids]
        compare_tick(codec, cmp, tf.tick, [f for f in got if f[0] not in rec_extra_ids], recorded,
                     sum(auth.refused.values()) > 0)
    if rep.truncated:
        cmp.truncated = rep.where
    return cmp, {"ticks_in_log": len(ticks)}


def _authentic(m, data: bytes) -> bytes:
    """An authenticated frame's signal bytes, its freshness and MAC blanked (dbc.secoc's layout)."""
    from dbc.codec import AUTHENTIC_BYTES

    return bytes(data[:AUTHENTIC_BYTES]) + bytes(len(data) - AUTHENTIC_BYTES)


def _schedulable(ticks: list, t_rec0: int, notes: list) -> list:
    """The ticks up to the first whose recorded time jumps more than MAX_GAP_S past everything
    before it, or lies more than MAX_RUN_S after the start: a real-time replay sleeps until each
    recorded time, so one corrupted tick or log time must not make it sleep for days."""
    latest = 0
    for i, tf in enumerate(ticks):
        for t in (*tf.input_times, tf.t_ns):
            rel = t - t_rec0
            if rel - latest > MAX_GAP_S * 1e9 or rel > MAX_RUN_S * 1e9:
                notes.append(f"tick {tf.tick}: its recorded time {rel / 1e9:.0f} s jumps past {latest / 1e9:.2f} s "
                             f"(more than {MAX_GAP_S:.0f} s, or past a {MAX_RUN_S / 3600:.0f} h run): "
                             f"replayed the {i} ticks before it")
                return ticks[:i]
            latest = max(latest, rel)
    return ticks


def format_summary(cmp: Comparison, info: dict, mode: str) -> str:
    lines = []
    lack = cmp.completeness.line() if cmp.completeness is not None else None
    if lack:
        lines.append(("INCOMPLETE LOG: " if cmp.incomplete else "WARNING: the log lacks frames: ") + lack)
    lines += [f"replay ({mode}) of {info.get('ticks_in_log', 0)} ticks, strategy {info.get('strategy', '?')}:",
              f"  frames compared {cmp.compared} (the ECU's frames of each acknowledged tick), identical {cmp.identical}, "
              f"differing {cmp.differing}, unmatched {cmp.missing}"]
    if cmp.left_out:
        names = {**LEFT_OUT, "unacked": "ECU frames of ticks never acknowledged"}
        lines.append("  left out (no input or output of a step): "
                     + ", ".join(f"{names.get(k, k)} {n}" for k, n in cmp.left_out.items()))
    if cmp.left_out.get("foreign"):
        lines.append(f"  WARNING: {cmp.left_out['foreign']} frames on the ECU's ids were not compared: the log holds "
                     "another node's frames, and on an id without E2E or SecOC a frame cannot say who sent it")
    if cmp.first:
        lines.append(f"  first difference: {cmp.first}")
    if cmp.truncated:
        lines.append(f"  WARNING: the log is truncated {cmp.truncated}; replayed what was readable")
    lines += [f"  WARNING: {n}" for n in cmp.notes]
    lines.append("  result: " + cmp.result)
    return "\n".join(lines)
