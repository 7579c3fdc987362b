"""The attacker: a third node on the rig's bus, doing what the attacks found against the E2E-only matrix did.

It has what any node on the bus has - a connection of its own, the DBC (a communication
matrix is no secret: ids, layouts, E2E data ids, rates) and every frame the others send -
and not the SecOC keys. It *sniffs*: the latest frame of every message (its alive counter,
or its freshness byte and MAC), and, for a replay, the frames of the replayed message that it
saw before the replay's window. It *injects* on the plant's tick, which it reads from the
plant's SIM_Sync frames like any node: each time a SIM_Sync(k) goes by, every attack whose
window holds k x 10 ms sends its frames at once. In lock-step that is between the plant's
SIM_Sync(k) and the ECU's answer to it - a node racing the ECU (the embedded rig pumps the
attacker before the ECU, so it always wins the race there; on a shared bus it is a process
of its own that answers the sync as fast as it can).

The attacks (``opener run --fault``, dbc.bus.faults' grammar):

* ``spoof:MSG`` - one forged MSG a tick: the signals of the latest frame seen, with the
  attacked signal (dbc.bus.faults.SPOOF_SIGNALS: rear torque 210 Nm, accelerator 100 %) or
  ``value``. E2E-only: the next alive counter and a CRC over the matrix's data id, so the
  receiver takes it and then drops the real frame behind it as a repeated counter: on that
  matrix it drove the rear motor to its 210 Nm envelope with the ECU in NORMAL, and took the
  ECU's pedals. Secured: the next freshness byte and the MAC of the latest authentic frame,
  copied - without the key no guess is better than any other (one in 2^24 verifies).
* ``spoof:MSG,frame=extended|error|fd`` - the same bytes on the same id as a 29-bit frame,
  an error frame or a CAN FD frame: a receiver that looks at the id and the bytes alone took
  them, and none of them is a frame of the matrix.
* ``replay:MSG`` - ``per_tick`` (2) frames a tick, re-sent in the order they were recorded,
  from the last ``RECORD_FRAMES`` authentic frames of MSG seen before the window. E2E-only,
  the first of a pair jumps the receiver's counter (rejected, but the receiver re-synchronises
  on it) and the second is then the next one and is taken: old commands got through after
  every jump. Secured, every one carries a freshness value already used: stale.
* ``forge-stop`` - SIM_Sync(tick, STOP) with the tick just seen: E2E-only, the ECU took it for
  the plant's last tick and the run ended; secured, its MAC does not verify. One frame at the
  start; with an end, one every tick until it.
* ``copy:MSG`` - every frame of MSG seen, re-sent unchanged ``times`` times (default 1) the
  moment it is seen: no key needed, and what a copy does to a handshake (SIM_FvSync,
  EM_FvSync) is the question - before a tick has gone by the window is measured from 0 s, so
  ``copy:SIM_FvSync@0`` copies the run's first handshake too.

Every injected frame is counted, per attack and message (``report``); the rig puts the
counts into its report and its log (/rig/events, event "attack-report"), beside what each
node rejected (event "rejected"), so the bench measures an attack from the log alone.

Where the ECU and the plant are two processes, the attacker is a third one
(``python -m vehicle_sim.bench.rig.attacker -i ... -c ... --fault ...``, started by the
rig): an interpreter of its own, so that neither it nor the rig's recorder waits for the
other's GIL (as a thread of the rig on udp_multicast, the recorder lost up to a third
of the attack window's frames). It says "listening" on stderr once its bus is open, and prints its
report as one JSON line on stdout when SIGTERM or SIGINT ends it.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path

import can
import orjson

from dbc.bus.faults import Fault, FaultError, attack_faults, faults_from_args, spoof_signal
from dbc.bus.frames import recv_or_none
from dbc.bus.opening import open_bus
from dbc.bus.options import add_bus_args, describe, resolve
from dbc.codec import AUTHENTIC_BYTES, Codec, MessageCodec, load_rig_codec
from dbc.common.cli import OneLineParser, run_main
from dbc.common.units import TICK_S
from dbc.lockstep import FLAG_RETRY, FLAG_STOP, HELLO_TICK, read_sync

RECORD_FRAMES = 500     # authentic frames kept per replayed message: its last 5 s at 10 ms
ECHO_MEMORY = 256       # frames this node sent that a transport may hand back to it (udp_multicast loops them)
LISTENING = "attacker: listening"   # the process's first line: the rig starts the plant after it


@dataclass
class _Attack:
    fault: Fault
    message: MessageCodec          # what it forges or replays (SIM_Sync for forge-stop)
    frame: str = "classic"
    injected: int = 0
    first_tick: int | None = None
    last_tick: int | None = None
    position: int = 0              # replay: the next recorded frame to re-send

    @property
    def name(self) -> str:
        return self.fault.describe()


class Attacker:
    """A third node on ``bus``: sniffs with ``handle`` (or ``pump`` / ``run``), injects on the plant's tick."""

    def __init__(self, codec: Codec, bus, attacks: list[Fault], log=None) -> None:
        self.codec = codec
        self.bus = bus
        self.log = log or (lambda s: None)
        self.sync = codec["SIM_Sync"]
        self.attacks = [_Attack(f, self.sync if f.kind == "forge-stop" else codec[f.target],
                                str(f.params.get("frame", "classic"))) for f in attacks]
        self.latest: dict[int, bytes] = {}
        # Replays record only before their window opens: the frames re-sent were all authentic.
        self._record_until: dict[int, float] = {}
        for a in self.attacks:
            if a.fault.kind == "replay":
                fid = a.message.frame_id
                self._record_until[fid] = min(self._record_until.get(fid, math.inf), a.fault.start_s)
        self.recorded: dict[int, deque] = {fid: deque(maxlen=RECORD_FRAMES) for fid in self._record_until}
        self._copies: dict[int, list[_Attack]] = {}
        for a in self.attacks:
            if a.fault.kind == "copy":
                self._copies.setdefault(a.message.frame_id, []).append(a)
        self.tick: int | None = None
        self.send_failures = 0
        self.rx_errors: dict[str, int] = {}
        self._echo: Counter = Counter()
        self._echo_order: deque = deque()
        self.stop_event = threading.Event()
        self._thread: threading.Thread | None = None

    # -- sniffing ------------------------------------------------------------------------
    def handle(self, msg) -> None:
        if msg.is_error_frame or msg.is_extended_id or msg.is_fd or msg.is_remote_frame:
            return  # no frame of the matrix (and this node's own non-classic frames, handed back)
        fid, data = msg.arbitration_id, bytes(msg.data)
        if self._echo[(fid, data)]:
            self._forget((fid, data))  # our own frame, looped back by the transport
            return
        m = self.codec.by_id.get(fid)
        if m is None:
            return
        if fid == self.sync.frame_id:
            got = read_sync(self.codec, data)
            if got is None:
                return
            self.latest[fid] = data
            tick, flags = got
            if tick != HELLO_TICK and not flags & (FLAG_STOP | FLAG_RETRY):
                self.on_tick(tick)
            return
        self.latest[fid] = data
        if fid in self._copies:
            self._copy(fid, data)
        until = self._record_until.get(fid)
        if until is not None and (self.tick is None or self.tick * TICK_S < until):
            self.recorded[fid].append(data)

    def pump(self) -> None:
        """Take in every frame waiting, without blocking (the embedded rig's lock-step: it injects
        from here, before the ECU is pumped)."""
        while True:
            msg = recv_or_none(self.bus, 0.0, self.rx_errors)
            if msg is None:
                return
            self.handle(msg)

    def run(self) -> None:
        while not self.stop_event.is_set():
            msg = recv_or_none(self.bus, 0.1, self.rx_errors)
            if msg is not None:
                self.handle(msg)

    def start(self) -> None:
        """Listen and inject in a thread of its own (the embedded rig in real time)."""
        self._thread = threading.Thread(target=self.run, name="attacker", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    # -- injecting -----------------------------------------------------------------------
    def on_tick(self, tick: int) -> None:
        self.tick = tick
        t = tick * TICK_S
        for a in self.attacks:
            f = a.fault
            if not f.active(t):
                continue
            if f.kind == "forge-stop" and math.isinf(f.end_s) and a.injected:
                continue  # without an end: the one STOP
            frames = self._frames(a, tick)
            for data in frames:
                self._send(a, data)
            if frames:
                if a.first_tick is None:
                    a.first_tick = tick
                    self.log(f"attacker: {a.name} starts at tick {tick}")
                a.last_tick = tick

    def _copy(self, fid: int, data: bytes) -> None:
        t = (self.tick or 0) * TICK_S
        for a in self._copies[fid]:
            if not a.fault.active(t):
                continue
            for _ in range(int(a.fault.params.get("times", 1))):
                self._send(a, data)
            if a.first_tick is None:
                a.first_tick = self.tick or 0
                self.log(f"attacker: {a.name} starts at tick {a.first_tick}")
            a.last_tick = self.tick or 0

    def _frames(self, a: _Attack, tick: int) -> list[bytes]:
        m, kind = a.message, a.fault.kind
        if kind == "copy":
            return []  # sent as each frame is seen (_copy), not on the tick
        if kind == "replay":
            rec = self.recorded.get(m.frame_id)
            if not rec:
                return []
            out = []
            for _ in range(int(a.fault.params.get("per_tick", 2))):
                out.append(rec[a.position % len(rec)])
                a.position += 1
            return out
        base = self.latest.get(m.frame_id)
        if base is None or len(base) != m.length:
            return []  # nothing to take the counter or the MAC from yet: wait for a frame
        if kind == "forge-stop":
            return [self.forge(m, {"tick": tick, "sync_flags": FLAG_STOP}, base, counter=tick & 0xF)]
        values = m.decode(base)
        forged = spoof_signal(m)
        assert forged is not None  # a spoof's message has a signal to forge: checked as its fault was read (dbc.bus.faults)
        signal, default = forged
        values[signal] = a.fault.params.get("value", default)
        return [self.forge(m, values, base)]

    @staticmethod
    def forge(m: MessageCodec, values: dict, base: bytes, counter: int | None = None) -> bytes:
        """A frame of ``m`` that passes every check a node without the keys can pass: after ``base``
        (the latest frame seen), the next alive counter with a valid CRC (E2E), or the next freshness
        byte with ``base``'s MAC (SecOC); the lock-step's SIM_Sync counts its tick (``counter``)."""
        if m.protected:
            return m.encode(values, counter if counter is not None else (m.counter(base) + 1) % 16)
        if m.secured:
            fv = (base[AUTHENTIC_BYTES] + 1) & 0xFF
            return m.encode(values)[:AUTHENTIC_BYTES] + bytes((fv,)) + bytes(base[AUTHENTIC_BYTES + 1:])
        return m.encode(values)

    def _send(self, a: _Attack, data: bytes) -> None:
        fid = a.message.frame_id
        msg = can.Message(arbitration_id=fid, data=data, is_extended_id=a.frame == "extended",
                          is_error_frame=a.frame == "error", is_fd=a.frame == "fd")
        if a.frame == "classic":
            key = (fid, data)
            self._echo[key] += 1
            self._echo_order.append(key)
            if len(self._echo_order) > ECHO_MEMORY:
                self._forget(self._echo_order.popleft())
        try:
            self.bus.send(msg)
        except (can.CanError, OSError):
            self.send_failures += 1  # not on the bus: not counted as injected
            return
        a.injected += 1

    def _forget(self, key) -> None:
        if self._echo[key] > 1:
            self._echo[key] -= 1
        else:
            self._echo.pop(key, None)

    # -- reporting -----------------------------------------------------------------------
    def report(self) -> dict:
        """What was injected: per attack (its spec, message, kind of frame, frames, first and last tick)."""
        return {"attacks": [{"attack": a.name, "kind": a.fault.kind, "message": a.message.name, "frame": a.frame,
                             "injected": a.injected, "first_tick": a.first_tick, "last_tick": a.last_tick}
                            for a in self.attacks],
                "injected": sum(a.injected for a in self.attacks), "send_failures": self.send_failures}


def main(argv: list[str] | None = None, prog: str = "python -m vehicle_sim.bench.rig.attacker") -> int:
    ap = OneLineParser(prog=prog, description="The rig's attacker: a third node on the bus that runs the attacks "
                                              "among --fault (spoof, replay, forge-stop) until SIGTERM")
    add_bus_args(ap)
    ap.add_argument("--dbc", type=Path, metavar="FILE", help="communication matrix (default dbc/opener.dbc)")
    ap.add_argument("--fault", action="append", metavar="SPEC", help="an attack (other faults are the nodes'; repeatable)")
    ap.add_argument("--scenario", type=Path, metavar="FILE", help="TOML file of [[fault]] entries")
    args = ap.parse_args(argv)
    return run_main("attacker", _run, args)


def _run(args) -> int:
    codec, _ = load_rig_codec(args.dbc)
    attacks = attack_faults(faults_from_args(args.fault, args.scenario, codec))
    if not attacks:
        raise FaultError("no attack among the faults (spoof, replay, forge-stop, copy): nothing to run")
    cfg = resolve(args)
    bus = open_bus(cfg, recorder=True)  # a queue as deep as the recorder's: it must miss no tick

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    att = Attacker(codec, bus, attacks, log=say)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: att.stop_event.set())
    say(f"{LISTENING} on {describe(cfg)}: {', '.join(f.describe() for f in attacks)}")
    try:
        att.run()
    finally:
        bus.shutdown()
    sys.stdout.buffer.write(orjson.dumps(att.report()) + b"\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
