"""The ECU's process shell: the bus, the clock, and the two ways of stepping.

Everything impure lives here; ``EnergyManager.step`` stays a function of its
inputs and the time it is handed.

* Lock-step (``run_lockstep``): the plant is the master. The ECU collects the
  frames of a tick and steps exactly once when the tick's ``SIM_Sync``
  arrives, with ``now = tick x 10 ms``; it answers with its commands and an
  ``EM_Ack`` of the tick. A repeated sync (the plant's retry after a lost
  ack) is answered with the ack again, never with a second step. A sync with
  tick ``HELLO`` starts a new run; one with the stop flag ends it.
* Real-time (``run_realtime``): a free-running 10 ms loop scheduled against
  absolute deadlines (next = start + k x period, never sleep(period)): sleep
  to 1 ms before the deadline, then spin. After a stall the loop skips the
  missed ticks instead of catching up - an ECU must step on fresh inputs, and
  running several steps back to back on the same frames would only replay
  stale data - and counts them as overruns; so does a wake-up a whole tick
  late. Each tick reads frames for at most half the period, and a frame is
  stamped with the tick it is read in: frames that come faster than the ECU
  reads them wait in the queue, never hold the step back.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from dbc.bus.faults import Fault
from dbc.bus.faulty import FaultyBus
from dbc.bus.frames import SendStats, frame, recv_or_none, send_with_retry
from dbc.bus.keys import load_keys
from dbc.codec import Codec
from dbc.common.rate import quiet_interpreter, realtime_setup, sleep_until
from dbc.common.units import TICKS_PER_S
from dbc.lockstep import FLAG_STOP, HELLO_TICK, read_sync
from dbc.secoc import SecOC
from firmware_py.can_io import TICK_S, CmacBudget, InputAssembler, OutputEncoder
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import OUTPUT_FIELDS, Outputs
from firmware_py.xcp.slave import XcpSlave

# The share of the 10 ms period the real-time loop spends reading frames before it steps.
DRAIN_SHARE = 0.5


@dataclass
class RunSummary:
    mode: str
    steps: int = 0
    duplicates: int = 0
    gaps: int = 0
    overruns: int = 0
    lateness_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rx_frames: int = 0
    foreign: int = 0               # frames with ids (or kinds) the ECU does not read
    rejected_sync: int = 0         # frames on SIM_Sync's id that fail its CRC: not ticks
    cmac_skipped: dict = field(default_factory=dict)  # frames on authenticated ids over the tick's MAC budget, by id
    tx_frames: int = 0
    tx_by_id: dict = field(default_factory=dict)
    stopped_by: str = ""
    rt_note: str = ""

    def timing(self) -> dict[str, float]:
        def pct(a, q):
            return float(np.percentile(a, q)) if a.size else math.nan
        return {"lateness_p50_us": pct(self.lateness_us, 50), "lateness_p99_us": pct(self.lateness_us, 99),
                "lateness_max_us": float(self.lateness_us.max()) if self.lateness_us.size else math.nan,
                "step_p50_us": pct(self.step_us, 50), "step_p99_us": pct(self.step_us, 99),
                "step_max_us": float(self.step_us.max()) if self.step_us.size else math.nan}


class EcuRuntime:
    def __init__(self, em: EnergyManager, codec: Codec, bus, state_sink: Callable[[EcuSnapshot], None] | None = None,
                 log: Callable[[str], None] | None = None, secoc: SecOC | None = None,
                 xcp: XcpSlave | None = None, calibration_sink: Callable[[dict], None] | None = None) -> None:
        """``xcp``: an XCP slave on the DBC's XCP_Cmd / XCP_Res ids (``firmware_py.xcp.slave``); every change
        of the calibration it makes goes to ``calibration_sink`` as a record (the log's /xcp/calibration)."""
        self.em = em
        self.xcp = xcp
        self.calibration_sink = calibration_sink
        self._xcp_cmd: int | None = None
        self._xcp_res = -1   # XCP_Res's id where there is a slave (its frames are sent only then)
        if xcp is not None:
            self._xcp_cmd, self._xcp_res = codec["XCP_Cmd"].frame_id, codec["XCP_Res"].frame_id
        self.codec = codec
        self._sync_id = codec["SIM_Sync"].frame_id
        self.bus = bus
        self.state_sink = state_sink
        self.log = log or (lambda s: None)
        if secoc is None and codec.secured:
            # In-process users (tests, benches) that name no keys: the development set. The process
            # entry point chooses the keys itself (dbc.bus.keys.keys_for_bus), and says which.
            secoc = SecOC(codec, load_keys(), "ecu", log=self.log)
        self.secoc = secoc
        self._peer_sync = secoc.peer_sync if secoc is not None else None
        self.stop_event = threading.Event()
        self._msgs: dict = {}
        self.send_stats = SendStats()
        self.now_s = 0.0  # the ECU's own time (tick x 10 ms): the clock of injected faults
        self._lockstep_inputs = False  # lock-step: E2E-only frames judged per tick (InputAssembler.hold)
        self.rx_errors: dict[str, int] = {}   # receive errors (a link that went down), by kind
        self._sync_seen: tuple[int, float] | None = None  # (plant tick, monotonic time it came)
        self.cmac_budget = CmacBudget(codec, secoc)  # the MAC checks a flood on an authenticated id may cost
        self._new_run()

    def inject_faults(self, faults: list[Fault], **options: Any) -> FaultyBus:
        """Put ``faults`` between this ECU and its bus, on its own clocks (``now_s``; ``bus_time`` for
        the bus-wide ones), its frames re-signed with its SecOC; the faulty bus owns the bus it wraps.
        ``options``: FaultyBus's (``embedded``, ``log``)."""
        self.bus = FaultyBus(self.bus, faults, "ecu", self.codec, lambda: self.now_s, bus_clock=self.bus_time,
                             secoc=self.secoc, **options)
        return self.bus

    def _new_run(self) -> None:
        encoder: OutputEncoder | None = getattr(self, "encoder", None)
        if encoder is not None:
            for k, v in encoder.sent.items():
                self._tx_total[k] = self._tx_total.get(k, 0) + v
        else:
            self._tx_total: dict[int, int] = {}
        self.em.reset()
        self.assembler = InputAssembler(self.codec, self.em.sup, self.secoc)
        if self.xcp is not None and self.xcp.binding is not None:
            # The calibration RAM outlives a run: the new supervisor runs on it, and the new run's
            # log starts with every value that differs from the files (tick 0), so it stands alone.
            self.xcp.binding.supervisor = self.assembler.supervisor
            self.xcp.binding.set_supervision()
        if self.xcp is not None:
            self._xcp_carried = self.xcp.differences()
        self.encoder = OutputEncoder(self.codec, self.secoc)
        self.last_tick: int | None = None
        self.summary: RunSummary | None = None
        self._lat_window: list[float] = []
        self._step_window: list[float] = []

    def tx_counts(self) -> dict[int, int]:
        """Frames sent per id since this runtime was created (over every run)."""
        out = dict(self._tx_total)
        for k, v in self.encoder.sent.items():
            out[k] = out.get(k, 0) + v
        return out

    def bus_time(self) -> float:
        """The plant's time as this ECU knows it (s): lock-step, the tick it serves; real
        time, the last SIM_Sync's tick plus the time since it came (the bus-wide faults' clock)."""
        if self._sync_seen is None or self.summary is None or self.summary.mode != "realtime":
            return self.now_s
        tick, t = self._sync_seen
        return tick * TICK_S + (time.monotonic() - t)

    # -- pieces shared by both modes ---------------------------------------------------
    def _send(self, frames: list[tuple[int, bytes]]) -> None:
        msgs, stats = self._msgs, self.send_stats
        for fid, data in frames:
            msg = msgs.get(fid)
            if msg is None:
                msg = msgs[fid] = frame(fid, data)
            else:  # reusing the Message object: cheaper than building one per frame
                msg.data = bytearray(data)
            send_with_retry(self.bus, msg, stats)
        if self.summary is not None:
            self.summary.tx_frames += len(frames)

    def _step(self, tick: int, now: float, overruns: int = 0) -> Outputs:
        s = self.summary
        xcp = self.xcp
        if xcp is not None:
            self._xcp_apply(tick)
        inp = self.assembler.inputs(now)
        t0 = time.perf_counter()
        out = self.em.step(inp, now)
        dt_us = (time.perf_counter() - t0) * 1e6
        self._last_inp = inp
        self._step_window.append(dt_us)
        extra = supervision_signals(self.assembler, tick)
        extra["overruns"] = overruns
        if tick % TICKS_PER_S == 0 and (self._lat_window or self._step_window):
            # The last second's figures for EM_Timing; plain sorting of 100 samples, no numpy in the loop.
            lat = sorted(self._lat_window) or [0.0]
            stp = sorted(self._step_window) or [0.0]
            extra.update(lateness_p50_us=lat[len(lat) // 2], lateness_p99_us=lat[min(len(lat) - 1, int(len(lat) * 0.99))],
                         lateness_max_us=lat[-1], step_time_p99_us=stp[min(len(stp) - 1, int(len(stp) * 0.99))])
            self._lat_window, self._step_window = [], []
        self._send(self.encoder.frames(out, extra, tick))
        if s is not None:
            s.steps += 1
        if self.state_sink is not None:
            # Snapshot only; the sink turns it into a record off the control thread.
            sp = self.em.split
            self.state_sink(EcuSnapshot(tick, now, out, self.em.strategy, sp.two_motor, sp.last_switch_t))
        return out

    # -- XCP (off the step's path: commands between steps, DTOs after the step's own frames) --
    def _slave(self) -> XcpSlave:
        """The XCP slave: the XCP paths run only where there is one (``_xcp_cmd`` is set then)."""
        assert self.xcp is not None
        return self.xcp

    def _xcp_apply(self, tick: int) -> None:
        recs = self._slave().apply_pending(tick)
        if self._xcp_carried:
            for r in self._xcp_carried:
                r["tick"] = tick
            recs = self._xcp_carried + recs
            self._xcp_carried = []
        if recs and self.calibration_sink is not None:
            for r in recs:
                self.calibration_sink(r)

    def _xcp_command(self, msg) -> None:
        for payload in self._slave().command(bytes(msg.data)):
            self._send_counted([(self._xcp_res, payload.ljust(8, b"\x00"))])

    def _xcp_daq(self, tick: int, out: Outputs) -> None:
        xcp = self._slave()
        dtos = xcp.sample(tick, self._last_inp, out)
        if not dtos:
            return
        if not xcp.fd:
            self._send_counted([(self._xcp_res, p.ljust(8, b"\x00")) for p in dtos])
            return
        # CAN FD: each DTO an FD frame of the least valid length (bit-rate switch where the bus has a data rate).
        sent = self.encoder.sent
        for p in dtos:
            msg = frame(self._xcp_res, xcp.dto_frame(p))
            msg.is_fd, msg.bitrate_switch = True, xcp.data_bitrate != xcp.bitrate
            send_with_retry(self.bus, msg, self.send_stats)
        sent[self._xcp_res] = sent.get(self._xcp_res, 0) + len(dtos)
        if self.summary is not None:
            self.summary.tx_frames += len(dtos)

    def _foreign(self, msg) -> bool:
        """A frame of no message of this matrix (error, remote, extended id, or FD on a classic
        id): counted and never read, whatever its id."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
            if self.summary is not None:
                self.summary.foreign += 1
            return True
        return False

    def _handshake(self, msg) -> bool:
        """The plant's freshness handshake frame: answered here. True if ``msg`` was one."""
        if self._peer_sync is None or self.secoc is None or msg.arbitration_id != self._peer_sync.frame_id:
            return False
        self._send_counted(self.secoc.on_sync(bytes(msg.data), time.monotonic()))
        return True

    def _send_counted(self, frames: list[tuple[int, bytes]]) -> None:
        """Frames outside the encoder's (the handshake's), counted with its per-id counts."""
        sent = self.encoder.sent
        for fid, _ in frames:
            sent[fid] = sent.get(fid, 0) + 1
        self._send(frames)

    def _hint(self) -> None:
        """Without a freshness session (this ECU restarted), or with a receiver that lost freshness
        sync (a gap beyond the window): ask the plant for a new session, now and then."""
        if self.secoc is not None and (self.secoc.session is None or self.secoc.lost_sync is not None):
            h = self.secoc.hint(time.monotonic())
            if h is not None:
                self._send_counted([h])

    def _receive(self, msg, tick_hint: int) -> None:
        fid = msg.arbitration_id
        if self._foreign(msg):
            return
        if self.assembler.accepts(fid):
            data = bytes(msg.data)
            if self._lockstep_inputs and self.assembler.hold(fid, data):
                # E2E-only: judged with the tick's other frames of its id at the SIM_Sync (InputAssembler)
                if self.summary is not None:
                    self.summary.rx_frames += 1
                return
            if not self.cmac_budget.admit(fid, data, tick_hint, time.monotonic()):
                return  # over this tick's MAC budget: dropped unverified (counted there)
            if not self.assembler.update(fid, data, tick_hint * TICK_S):
                self._hint()
            if self.summary is not None:
                self.summary.rx_frames += 1
        elif self.summary is not None:
            self.summary.foreign += 1

    # -- lock-step ---------------------------------------------------------------------
    def run_lockstep(self, exit_on_stop: bool = True, idle_timeout: float | None = None) -> RunSummary:
        """Serve lock-step ticks until the plant stops the run (or a signal/idle timeout)."""
        summary = self._begin_lockstep(exit_on_stop)
        idle_since = time.monotonic()
        while not self.stop_event.is_set() and not self._ls_done:
            msg = recv_or_none(self.bus, 0.2, self.rx_errors)
            if msg is None:
                if idle_timeout is not None and time.monotonic() - idle_since > idle_timeout:
                    summary.stopped_by = "idle timeout"
                    break
                continue
            idle_since = time.monotonic()
            self.handle_lockstep(msg)
        return self._end_lockstep()

    def _begin_lockstep(self, exit_on_stop: bool = True) -> RunSummary:
        self._exit_on_stop = exit_on_stop
        self._lockstep_inputs = True
        self._ls_done = False
        self.summary = RunSummary("lockstep")
        return self.summary

    def _end_lockstep(self) -> RunSummary:
        s = self.summary
        if s is None:   # ended before it began (no frame was ever handled): an empty run
            s = self._begin_lockstep(self._exit_on_stop if hasattr(self, "_exit_on_stop") else True)
        if not s.stopped_by:
            s.stopped_by = "signal"
        s.tx_by_id = self.tx_counts()
        s.cmac_skipped = dict(self.cmac_budget.dropped)
        return s

    def pump(self) -> None:
        """Handle every frame already waiting, without blocking: lets a single-threaded
        bench run the ECU cooperatively (the embedded rig) through the same bus."""
        if self.summary is None:
            self._begin_lockstep(True)
        while not self._ls_done:
            msg = recv_or_none(self.bus, 0.0, self.rx_errors)
            if msg is None:
                return
            self.handle_lockstep(msg)

    def _read_sync(self, msg, tick: int) -> tuple[int, int] | None:
        """(tick, flags) of a SIM_Sync this ECU may act on: intact, and verified where authenticated
        (within the MAC budget of ``tick``, the tick being served)."""
        data = bytes(msg.data)
        sync = self.codec["SIM_Sync"]
        got = read_sync(self.codec, data)
        if got is not None and sync.secured:
            if not self.cmac_budget.admit(sync.frame_id, data, tick, time.monotonic()):
                return None  # over the budget: dropped unverified (counted there), not a rejected sync
            if self.secoc is None or self.secoc.verify(sync, data, time.monotonic()) is not None:
                got = None
                self._hint()
        if got is None and self.summary is not None:
            self.summary.rejected_sync += 1  # a forged, replayed or damaged frame on the sync id: not a tick
        return got

    def _running(self) -> RunSummary:
        """The summary of the lock-step run being served (handle_lockstep runs between
        _begin_lockstep and _end_lockstep)."""
        assert self.summary is not None
        return self.summary

    def _dispatch(self, msg, tick: int) -> tuple[int, int] | None:
        """One received frame, as both loops take it, ``tick`` the tick it counts for: a foreign
        frame counted, the handshake answered, an XCP command served, an input taken; a SIM_Sync
        this ECU may act on is returned as (tick, flags) for the loop to act on, anything else None."""
        if self._foreign(msg) or self._handshake(msg):
            return None
        fid = msg.arbitration_id
        if fid == self._xcp_cmd:
            self._xcp_command(msg)
            return None
        if fid != self._sync_id:
            self._receive(msg, tick)
            return None
        return self._read_sync(msg, tick)

    def handle_lockstep(self, msg) -> None:
        got = self._dispatch(msg, self.last_tick + 1 if self.last_tick is not None else 0)
        if got is None:
            return
        tick, flags = got
        if tick == HELLO_TICK:
            summary = self.summary
            self._new_run()
            self.summary = summary
            self._send([self.encoder.ack_frame(HELLO_TICK, 0)])
            self.log("ecu: new run")
            return
        mode = self.em.last.ecu_mode if self.em.last else 0
        if flags & FLAG_STOP:
            self._send([self.encoder.ack_frame(tick, mode)])
            self._running().stopped_by = "stop from the plant"
            if self._exit_on_stop:
                self._ls_done = True
                return
            summary = self.summary
            self._new_run()
            self.summary = summary
            return
        if self.last_tick is not None and tick <= self.last_tick:
            self._running().duplicates += 1  # our ack was lost: acknowledge again, do not step twice
            self._send([self.encoder.ack_frame(tick, mode)])
            return
        if self.last_tick is not None and tick > self.last_tick + 1:
            self._running().gaps += tick - self.last_tick - 1
        self.now_s = tick * TICK_S
        # The tick's E2E-only frames, at the time they were stamped with on arrival before holding them
        if not self.assembler.take_tick(tick, ((self.last_tick + 1) if self.last_tick is not None else 0) * TICK_S):
            self._hint()
        out = self._step(tick, tick * TICK_S)
        self._send([self.encoder.ack_frame(tick, out.ecu_mode)])
        self.last_tick = tick
        if self.xcp is not None:
            self._xcp_daq(tick, out)

    # -- real time ---------------------------------------------------------------------
    def run_realtime(self, duration_s: float | None = None, period: float = TICK_S, rt: bool = True) -> RunSummary:
        with quiet_interpreter():
            return self._run_realtime(duration_s, period, rt)

    def _run_realtime(self, duration_s: float | None, period: float, rt: bool) -> RunSummary:
        s = self.summary = RunSummary("realtime", rt_note=realtime_setup(rt))
        self._lockstep_inputs = False
        self.assembler.drop_held()
        self.log(f"ecu: real-time loop, {s.rt_note}")
        n_max = int(round(duration_s / period)) if duration_s else None
        lat = np.zeros(n_max if n_max else 1 << 16)
        stp = np.zeros_like(lat)
        t0 = time.monotonic() + 0.05
        k = 0
        n = 0
        last_sync: int | None = None
        bus = self.bus
        while not self.stop_event.is_set() and (n_max is None or n < n_max):
            deadline = t0 + k * period
            wake = sleep_until(deadline)
            late = (wake - deadline) * 1e6
            self._lat_window.append(late)
            if wake - deadline >= period:  # woke a whole tick late or more: step in the tick it is now
                skip = int((wake - deadline) // period)
                s.overruns += skip
                k += skip
            drain_end = wake + period * DRAIN_SHARE
            stop = False
            # What arrived since the last step, for at most DRAIN_SHARE of the period: a frame is
            # stamped with the tick it is read in, and frames that keep coming faster than this
            # process reads them wait for the next tick instead of holding the step back.
            while time.monotonic() < drain_end:
                msg = recv_or_none(bus, 0.0, self.rx_errors)
                if msg is None:
                    break
                got = self._dispatch(msg, k)
                if got is None:
                    continue
                if got[1] & FLAG_STOP and (last_sync is None or 0 <= got[0] - last_sync <= 100):
                    stop = True  # only the plant's own tick stream may end the run
                elif got[0] != HELLO_TICK:
                    last_sync = got[0]
                    self._sync_seen = (last_sync, time.monotonic())
            if stop:
                s.stopped_by = "stop from the plant"
                break
            self.now_s = k * period
            t_step = time.perf_counter()
            out = self._step(k, k * period, s.overruns)
            if self.xcp is not None:
                self._xcp_daq(k, out)
            if n >= lat.size:
                lat = np.concatenate([lat, np.zeros_like(lat)])
                stp = np.concatenate([stp, np.zeros_like(stp)])
            lat[n] = late
            stp[n] = (time.perf_counter() - t_step) * 1e6
            n += 1
            k += 1
            behind = time.monotonic() - (t0 + k * period)
            if behind > 0.0:  # missed the next deadline: skip to the next one ahead
                skip = int(behind // period) + 1
                s.overruns += skip
                k += skip
        s.lateness_us, s.step_us = lat[:n], stp[:n]
        s.cmac_skipped = dict(self.cmac_budget.dropped)
        if not s.stopped_by:
            s.stopped_by = "duration" if n_max is not None and n >= n_max else "signal"
        s.tx_by_id = self.tx_counts()
        return s


def supervision_signals(assembler: InputAssembler, tick: int) -> dict:
    """The status signals the supervision computes (input validity; EM_Diag's counts once a second).

    A function of the frames received, so a replay computes them as the live ECU did."""
    extra: dict = {"input_validity": assembler.validity()}
    if tick % TICKS_PER_S == 0 and assembler.secoc is not None:
        extra.update(assembler.secoc.diag_signals())  # EM_AuthDiag
    sup = assembler.supervisor
    if tick % TICKS_PER_S == 0 and sup is not None:
        t = sup.totals()
        extra.update(rejected_crc=t.get("crc", 0), rejected_counter=t.get("counter_repeat", 0) + t.get("counter_jump", 0),
                     rejected_length=t.get("length", 0), implausible=t.get("implausible", 0),
                     timeouts=t.get("timeout", 0))
    return extra


class EcuSnapshot(NamedTuple):
    """What the runtime hands its state sink after a step: taken on the control thread, made
    into a record (``state_record``) off it. The inputs are not in it: they are on the bus
    already (the decoded /can/ channels)."""
    tick: int
    now: float
    outputs: Outputs
    strategy: str
    two_motor: bool          # the split's state: both motors driving
    last_switch_t: float     # when the split last switched (inf: never)


def state_record(snapshot: EcuSnapshot) -> dict:
    """The ECU's internal state after a step, flat, for the recorder's /ecu/state channel: what
    only the ECU knows - every output (the torque demand and the split among them) and the
    split's state."""
    tick, now, out, strategy, two_motor, last_switch = snapshot
    rec = {"tick": tick, "now_s": now, "strategy": strategy}
    for k in OUTPUT_FIELDS:
        rec[k] = getattr(out, k)
    rec["split_two_motor"] = two_motor
    rec["split_last_switch_s"] = last_switch if math.isfinite(last_switch) else None
    return rec
