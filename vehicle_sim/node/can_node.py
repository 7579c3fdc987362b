"""The plant on the bus: its ECUs' frames out, the energy manager's commands in.

Two controllers for the closed loop (``vehicle_sim.loop.runner.run_offline``), so
the CAN rig drives the plant through exactly the same loop as the offline
simulation:

* ``LockstepMaster`` - per tick: send the tick's frames and ``SIM_Sync(k)``,
  wait for ``EM_Ack(k)`` (collecting the EM's frames on the way), use its
  commands; with a recorder gate, tick k starts only once the recorder holds
  tick k - WINDOW (``vehicle_sim.node.recorder_gate``). No wall-clock sleep anywhere. A missing ack (a
  lost sync or ack) is retried with backoff (``RETRY_FIRST_S``, doubling up to the ack timeout)
  until the deadline (``STALL_S``, 10 s of no answer); only then the run stops, with an error
  naming the tick, the retries and what was seen on the plant's ids meanwhile.
* ``RealtimeMaster`` - the plant runs free at 10 ms absolute deadlines and uses
  the latest commands that have arrived.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from dbc.bus.filters import receive_ids
from dbc.bus.frames import SendStats, frame, recv_or_none, send_with_retry
from dbc.bus.keys import load_keys
from dbc.bus.opening import rx_queue_drops
from dbc.common.errors import EXIT_FAILED, OpenerError
from dbc.common.rate import sleep_until
from dbc.e2e import E2EReceiver
from dbc.lockstep import FLAG_RETRY, FLAG_STOP, HELLO_TICK, period_ticks, read_ack, read_sync, sync_data
from dbc.secoc import SecOC
from vehicle_sim.loop.controller import Commands
from vehicle_sim.node.signals import sensor_signals
from vehicle_sim.plant.model import DT, Sensors

PLANT_NODES = ("VEHICLE", "INV_F", "INV_R", "BMS", "ESP", "CLUTCH")
COMMAND_TIMEOUT_TICKS = 3   # as the EM's own inputs: three periods of its 10 ms command frame
HANDSHAKE_RETRY_S = 0.5     # the plant repeats an unanswered freshness-session request this often
RETRY_FIRST_S = 0.25        # lock-step: the first retry of an unacknowledged tick after this (or the ack timeout)
STALL_S = 10.0              # lock-step: a tick unacknowledged this long (or the ack timeout, if longer) stops the run


def plant_receive_ids(codec) -> set[int]:
    """The ids the plant reads (its acceptance filters, dbc.bus.opening.open_bus ``consumes``): the DBC's
    receive list of its nodes (the EM's commands, status and acknowledgement, the EM's handshake
    frame), and SIM_Sync, which the plant sends itself but watches: a SIM_Sync it did not send is
    another node pacing the EM or a forged STOP, named in the report and in a stop's message."""
    return receive_ids(codec, (*PLANT_NODES, "SIM")) | {codec["SIM_Sync"].frame_id}


class LockstepError(OpenerError, RuntimeError):
    """The lock-step protocol broke; the message is one line naming the tick."""

    code = EXIT_FAILED  # the run could not go on


@dataclass
class PortStats:
    tx_by_id: dict = field(default_factory=dict)
    rx_by_id: dict = field(default_factory=dict)
    retries: int = 0
    late_acks: int = 0
    rx_rejected: int = 0      # frames on EM_Ack's id that fail its CRC or authentication
    rx_errors: dict = field(default_factory=dict)   # receive errors (a link that went down), by kind
    foreign: int = 0          # frames not of this matrix: extended ids, error, remote and FD frames
    foreign_syncs: list = field(default_factory=list)   # SIM_Sync (tick, flags) this plant did not send
    not_em: dict = field(default_factory=dict)   # frames on the plant's ids that were not the EM's, by id
    retried_ticks: int = 0    # lock-step ticks that needed at least one retry
    longest_wait_s: float = 0.0   # lock-step: the longest a retried tick waited for its acknowledgement

    def odd(self, fid: int) -> None:
        self.not_em[fid] = self.not_em.get(fid, 0) + 1

    @property
    def tx(self) -> int:
        return sum(self.tx_by_id.values())


class PlantPort:
    """Encodes the plant ECUs' frames from the sensors, decodes the EM's frames."""

    def __init__(self, codec, bus, secoc: SecOC | None = None) -> None:
        self.codec = codec
        self.bus = bus
        if secoc is None and codec.secured:
            secoc = SecOC(codec, load_keys(), "plant")  # in-process users naming no keys: the development set
        self.secoc = secoc
        self.hs_id = secoc.peer_sync.frame_id if secoc is not None and secoc.peer_sync is not None else None
        self.unsent_no_session = 0  # authenticated frames not sent for want of a freshness session
        self.messages = tuple(m for m in codec.messages if set(m.senders) & set(PLANT_NODES))
        self.period = {m.frame_id: period_ticks(m.cycle_time_ms) for m in self.messages}   # the lock-step's schedule
        self.counters = {m.frame_id: 0 for m in self.messages}
        self.sync = codec["SIM_Sync"]
        self.ack_id = codec["EM_Ack"].frame_id
        self.cmd = codec["EM_TorqueCmd"]
        self.status = codec["EM_Status"]
        self.stats = PortStats(tx_by_id={m.frame_id: 0 for m in self.messages} | {self.sync.frame_id: 0})
        self.commands = Commands(0.0, 0.0, True, False, 0.5, 0.0)
        # One reusable python-can Message per id: constructing one per frame costs more than encoding it.
        self._msg = {m.frame_id: frame(m.frame_id, bytes(m.length)) for m in self.messages}
        self._sync_msg = frame(self.sync.frame_id, bytes(self.sync.length))
        self._wanted = {self.ack_id, self.cmd.frame_id, self.status.frame_id}
        self._ack = codec["EM_Ack"]
        self._sent_syncs: dict[tuple[int, int], None] = {}   # the last syncs sent, to tell our echo from a forgery
        self.send_stats = SendStats()
        # The plant checks what it receives too: E2E on the commands, and their timeout.
        self.cmd_e2e = E2EReceiver(self.cmd, secoc)
        self.status_e2e = E2EReceiver(self.status, secoc)
        self.last_cmd_tick: int | None = None
        self.tick = 0
        self.timeout_ticks = 0          # ticks driven with the traction off for want of commands
        self.timeout_episodes = 0
        self._timed_out = False
        self.log = lambda s: None

    def send_frames(self, sens: Sensors, tick: int) -> None:
        values = sensor_signals(sens)
        bus, stats, msgs, counters, period = self.bus, self.stats.tx_by_id, self._msg, self.counters, self.period
        secoc = self.secoc
        for m in self.messages:
            fid = m.frame_id
            if tick % period[fid]:
                continue
            c = counters[fid]
            counters[fid] = (c + 1) % 16
            msg = msgs[fid]
            data = m.encode(values, c)
            if m.secured:
                if secoc is None or secoc.session is None:
                    self.unsent_no_session += 1  # never an unauthenticated frame of a secured message
                    continue
                data = secoc.sign(m, data)
            msg.data = bytearray(data)
            send_with_retry(bus, msg, self.send_stats)
            stats[fid] += 1

    def send_sync(self, tick: int, flags: int = 0) -> None:
        if self.sync.secured and not self.has_session:
            self.unsent_no_session += 1  # a tick nobody could verify (real time, before the EM answered)
            return
        msg = self._sync_msg
        msg.data = bytearray(sync_data(self.codec, tick, flags, self.secoc))
        sent = self._sent_syncs
        sent[(tick, flags)] = None
        if len(sent) > 8:
            del sent[next(iter(sent))]
        send_with_retry(self.bus, msg, self.send_stats)
        self.stats.tx_by_id[self.sync.frame_id] += 1

    def handle(self, msg) -> int | None:
        """Take in one received frame; returns the acknowledged tick for an EM_Ack."""
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            # The matrix is classic 11-bit data frames: anything else is not the EM's (the ECU ignores it too).
            self.stats.foreign += 1
            self.stats.odd(fid)
            return None
        if fid == self.sync.frame_id:
            self._foreign_sync(bytes(msg.data))
            return None
        if fid == self.hs_id and self.secoc is not None:
            self.send_raw(self.secoc.on_sync(bytes(msg.data), self.tick * DT))
            return None
        if fid not in self._wanted:
            return None  # our own frames (echoed by some transports) and foreign traffic
        self.stats.rx_by_id[fid] = self.stats.rx_by_id.get(fid, 0) + 1
        if fid == self.ack_id:
            data = bytes(msg.data)
            ack = read_ack(self.codec, data)
            if ack is not None and self._ack.secured and (
                    self.secoc is None or self.secoc.verify(self._ack, data, self.tick * DT) is not None):
                ack = None  # forged or replayed: not the EM's acknowledgement
            if ack is None:
                self.stats.rx_rejected += 1  # not a frame the EM sent: ignore it
                self.stats.odd(fid)
                self._resync_if_lost()
                return None
            return ack[0]
        if fid == self.cmd.frame_id:
            data = bytes(msg.data)
            if self.cmd_e2e.check(data, self.tick * DT) is not None:
                self.stats.odd(fid)
                self._resync_if_lost()
                return None  # rejected as a whole, counted in cmd_e2e.rejected
            d = self.cmd.decode(data)
            self.last_cmd_tick = self.tick
            c = self.commands
            self.commands = Commands(d["torque_cmd_front_nm"], d["torque_cmd_rear_nm"], d["front_clutch_close"] > 0.5,
                                     d["sync_request"] > 0.5, c.u_f, c.torque_demand_nm)
        elif fid == self.status.frame_id:
            data = bytes(msg.data)
            if self.status_e2e.check(data, self.tick * DT) is not None:
                self.stats.odd(fid)
                return None  # rejected as a whole, counted in status_e2e.rejected
            d = self.status.decode(data)
            c = self.commands
            self.commands = Commands(c.torque_front_nm, c.torque_rear_nm, c.front_clutch_close, c.sync_request,
                                     d["u_f"], d["torque_demand_nm"])
        return None


    def send_raw(self, frames: list[tuple[int, bytes]]) -> None:
        for fid, data in frames:
            send_with_retry(self.bus, frame(fid, data), self.send_stats)
            self.stats.tx_by_id[fid] = self.stats.tx_by_id.get(fid, 0) + 1

    def start_session(self) -> None:
        """Ask the EM for a new freshness session (the answer is taken in by ``handle``)."""
        if self.secoc is not None:
            self.send_raw([self.secoc.start()])

    def _resync_if_lost(self) -> None:
        """A receiver of this plant lost freshness sync (dbc.secoc): the master starts a new session."""
        if self.secoc is not None and self.secoc.resync_due():
            self.start_session()

    @property
    def has_session(self) -> bool:
        return self.secoc is None or self.secoc.session is not None

    def _foreign_sync(self, data: bytes) -> None:
        """A SIM_Sync on the bus that this plant did not send (its own echo aside): another node paces
        the lock-step, or forged a STOP. Counted, said once, and named when the run then stops."""
        got = read_sync(self.codec, data)
        if got is None:
            self.stats.odd(self.sync.frame_id)  # not a sync at all (its CRC fails): not ours either
            return
        if got in self._sent_syncs:
            return
        self.stats.odd(self.sync.frame_id)
        self.stats.foreign_syncs.append(got)
        if len(self.stats.foreign_syncs) == 1:
            what = "STOP" if got[1] & FLAG_STOP else f"tick {got[0]}"
            self.log(f"sim: a SIM_Sync ({what}) this plant did not send is on the bus at tick {self.tick}: "
                     "another node is sending the plant's frames")

    def commands_for(self, tick: int) -> Commands:
        """The EM's commands for this tick - or, when none valid has come for
        COMMAND_TIMEOUT_TICKS, no traction at all: the car coasts and the ESP
        brakes by friction alone (the driver's brake pedal still works)."""
        last = self.last_cmd_tick
        if last is not None and tick - last <= COMMAND_TIMEOUT_TICKS:
            if self._timed_out:
                self._timed_out = False
                self.log(f"sim: energy-manager commands back at tick {tick}")
            return self.commands
        if last is None and tick <= COMMAND_TIMEOUT_TICKS:
            return self.commands
        if not self._timed_out:
            self._timed_out = True
            self.timeout_episodes += 1
            self.log(f"sim: no valid energy-manager command since tick {last}; at tick {tick} "
                     "traction off, friction brakes only")
        self.timeout_ticks += 1
        c = self.commands
        return Commands(0.0, 0.0, c.front_clutch_close, False, c.u_f, 0.0)


class LockstepMaster:
    """Bench controller: each ``step`` is one lock-step tick over the bus."""

    name = "ecu-over-can"

    def __init__(self, codec, bus, ack_timeout_s: float = 2.0, hello_timeout_s: float = 30.0, log=None,
                 pump=None, secoc=None, gate=None, stall_s: float = STALL_S) -> None:
        """``ack_timeout_s``: the longest wait between two retries of a tick; ``stall_s``: how long a
        tick may go unacknowledged, over all its retries, before the run stops (at least the ack timeout)."""
        self.pump = pump  # a cooperative ECU in the same thread (embedded rig), else None
        self.gate = gate  # a RecorderGate (vehicle_sim.node.recorder_gate): wait for the recorder, else None
        self.port = PlantPort(codec, bus, secoc)
        self.bus = bus
        self.ack_timeout = ack_timeout_s
        self.stall = max(stall_s, ack_timeout_s)
        self.hello_timeout = hello_timeout_s
        self.log = log or (lambda s: None)
        self.port.log = self.log
        self.tick = 0
        self.started = False

    def hello(self) -> None:
        """Start a run: a new freshness session (dbc.secoc), then SIM_Sync(HELLO) repeated until
        the EM answers (it resets itself)."""
        t_end = time.monotonic() + self.hello_timeout
        port = self.port
        while port.secoc is not None and time.monotonic() < t_end:
            port.start_session()
            if self.pump is not None:
                self.pump()
            t_try = time.monotonic() + HANDSHAKE_RETRY_S
            while time.monotonic() < t_try and port.secoc.starting:
                msg = recv_or_none(self.bus, max(0.0, t_try - time.monotonic()), port.stats.rx_errors)
                if msg is not None:
                    port.handle(msg)
            if not port.secoc.starting:
                if self.pump is not None:
                    self.pump()  # the EM takes in the CONFIRM before the HELLO
                break
        while time.monotonic() < t_end:
            self.port.send_sync(HELLO_TICK)
            if self.pump is not None:
                self.pump()
            t_try = time.monotonic() + 0.5
            while time.monotonic() < t_try:
                msg = recv_or_none(self.bus, max(0.0, t_try - time.monotonic()), self.port.stats.rx_errors)
                if msg is not None and self.port.handle(msg) == HELLO_TICK:
                    self.started = True
                    return
        raise LockstepError(f"no energy manager answered within {self.hello_timeout:g} s "
                            "(start it with: python -m firmware_py, on the same bus)")

    def _wait_ack(self, tick: int, wait: float | None = None) -> bool:
        if self.pump is not None:
            self.pump()
        t_end = time.monotonic() + (self.ack_timeout if wait is None else wait)
        port, bus = self.port, self.bus
        while True:
            rest = t_end - time.monotonic()
            if rest <= 0.0:
                return False
            msg = recv_or_none(bus, rest, port.stats.rx_errors)
            if msg is None:
                continue  # the time is up (checked above), or a receive error: wait on
            acked = port.handle(msg)
            if acked == tick:
                return True
            if acked is not None:
                port.stats.late_acks += 1

    def _ride_out(self, k: int, t_start: float) -> None:
        """Tick ``k`` unacknowledged after its first wait: SIM_Sync(k, RETRY) again, each wait twice
        the last (up to the ack timeout), until an ack or the stall deadline. The EM answers a
        repeated tick with its ack again and never steps twice (firmware_py.runtime), so a
        retried tick is the same tick in the log and in a replay."""
        st = self.port.stats
        seen0, drops0, retries0 = dict(st.not_em), rx_queue_drops(self.bus), st.retries
        wait = min(RETRY_FIRST_S, self.ack_timeout)
        st.retried_ticks += 1
        while True:
            waited = time.monotonic() - t_start
            if waited >= self.stall:
                break
            wait = min(2 * wait, self.ack_timeout, self.stall - waited)
            st.retries += 1
            if st.retries - retries0 == 1:
                self.log(f"sim: no acknowledgement for tick {k} within {waited:.2g} s; retrying until {self.stall:g} s")
            self.port.send_sync(k, FLAG_RETRY)
            if self._wait_ack(k, wait):
                st.longest_wait_s = max(st.longest_wait_s, time.monotonic() - t_start)
                return
        raise LockstepError(f"lock-step stopped at tick {k} ({k * DT:.2f} s): no acknowledgement from the energy "
                            f"manager in {time.monotonic() - t_start:.1f} s and {st.retries - retries0} retries; "
                            + self._seen_text(seen0, drops0))

    def _seen_text(self, seen0: dict, drops0: int | None) -> str:
        """What this plant heard on its ids while the tick waited, said as counted (no guess at why)."""
        st = self.port.stats
        names = {m.frame_id: m.name for m in self.port.codec.messages}
        diff = {fid: n - seen0.get(fid, 0) for fid, n in st.not_em.items() if n > seen0.get(fid, 0)}
        parts = [f"{n} on {names.get(fid, 'id')} (0x{fid:X})" for fid, n in sorted(diff.items())]
        text = ("frames on the plant's ids that were not the energy manager's meanwhile: " + ", ".join(parts)
                if parts else "no frame on the plant's ids that was not the energy manager's meanwhile")
        n_sync = diff.get(self.port.sync.frame_id, 0)
        syncs = st.foreign_syncs
        if n_sync and syncs:
            first = syncs[max(0, len(syncs) - n_sync)]
            text += (f" (SIM_Sync frames this plant did not send among them, the last "
                     f"{'a STOP' if syncs[-1][1] & FLAG_STOP else 'tick ' + str(syncs[-1][0])}"
                     f", the first {'a STOP' if first[1] & FLAG_STOP else 'tick ' + str(first[0])})")
        if not n_sync and syncs:   # before the wait: what may have ended the EM's run (a forged STOP)
            stops = sum(1 for _, f in syncs if f & FLAG_STOP)
            text += (f"; earlier in the run: {len(syncs)} SIM_Sync frames this plant did not send ({stops} of them "
                     f"a STOP; the last {'a STOP' if syncs[-1][1] & FLAG_STOP else 'tick ' + str(syncs[-1][0])})")
        drops = rx_queue_drops(self.bus)
        if drops is not None and drops0 is not None and drops > drops0:
            text += f"; {drops - drops0} frames lost at the plant's full receive queue"
        return text

    def step(self, sens: Sensors) -> Commands:
        if not self.started:
            self.hello()
        k = self.tick
        self.port.tick = k
        if self.gate is not None:
            self.gate.before_tick(k)   # the recorder holds tick k - WINDOW: its queue cannot overflow
        if self.port.secoc is not None and self.port.secoc.starting and k % int(HANDSHAKE_RETRY_S / DT) == 0:
            self.port.start_session()  # a resync's REQUEST again, until the EM answers
        self.port.send_frames(sens, k)
        t_sent = time.monotonic()
        self.port.send_sync(k)
        if not self._wait_ack(k, min(RETRY_FIRST_S, self.ack_timeout)):
            self._ride_out(k, t_sent)
        self.tick += 1
        return self.port.commands_for(k)

    def close(self) -> None:
        """End the run: the stop flag, and a short wait for its ack."""
        if not self.started:
            return
        self.port.send_sync(self.tick, FLAG_STOP)
        self._wait_ack(self.tick)


class RealtimeMaster:
    """Bench controller: paces the plant at 10 ms absolute deadlines, latest commands win."""

    name = "ecu-over-can-realtime"

    def __init__(self, codec, bus, period: float = DT, log=None, secoc=None) -> None:
        self.port = PlantPort(codec, bus, secoc)
        self.bus = bus
        self.period = period
        self.tick = 0
        self.t0: float | None = None
        self.lateness_us: list[float] = []
        self.overruns = 0
        self.log = log or (lambda s: None)
        self.port.log = self.log

    def step(self, sens: Sensors) -> Commands:
        if self.t0 is None:
            self.t0 = time.monotonic() + 0.05
        deadline = self.t0 + self.tick * self.period
        wake = sleep_until(deadline)
        self.lateness_us.append((wake - deadline) * 1e6)
        k = self.port.tick = self.tick
        while True:
            msg = recv_or_none(self.bus, 0.0, self.port.stats.rx_errors)
            if msg is None:
                break
            self.port.handle(msg)
        port = self.port
        if (port.secoc is not None and (port.secoc.session is None or port.secoc.starting)
                and k % int(HANDSHAKE_RETRY_S / self.period) == 0):
            port.start_session()  # until the EM answers (the same REQUEST): no authenticated frame goes out before
        self.port.send_frames(sens, k)
        self.port.send_sync(k)
        self.tick += 1
        if time.monotonic() > self.t0 + self.tick * self.period:
            self.overruns += 1
        return self.port.commands_for(k)

    def close(self) -> None:
        self.port.send_sync(self.tick, FLAG_STOP)
