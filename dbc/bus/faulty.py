"""``FaultyBus``: a python-can bus wrapper that misbehaves on schedule.

It applies to what its node sends the faults of dbc.bus.faults that concern that node
(a message it sends, a signal in such a message, itself), on the node's own clock, and
the bus-wide ones (busdown, noise) on the plant's tick as far as the node knows it.
"""

from __future__ import annotations

import errno
import math
import os
import random
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from dbc.bus.faults import ATTACK_KINDS, BUS_KINDS, MESSAGE_KINDS, NODE_KINDS, SIGNAL_KINDS, Fault

if TYPE_CHECKING:
    from dbc.secoc import SecOC

@dataclass
class FaultStats:
    dropped: int = 0
    delayed: int = 0
    duplicated: int = 0
    corrupted: int = 0
    altered: int = 0          # signal faults (freeze / jump / nan)
    send_failures: int = 0    # busdown / txfull raised to the sender
    noise: int = 0
    blocked_rx: int = 0
    onset_s: dict = field(default_factory=dict)   # fault -> the node's time when it first acted

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v}


class FaultyBus(can.BusABC):
    """Wraps ``bus`` for ``node``; ``clock()`` is the node's own time in seconds.

    ``bus_clock()`` is the time of the bus-wide faults (busdown, noise): the plant's
    tick time as far as this node knows it, so that a bus outage is one event for
    both nodes even in real time, where each node's own clock started when it did."""

    def __init__(self, bus, faults: list[Fault], node: str, codec, clock: Callable[[], float],
                 embedded: bool = False, log=None, owns_bus: bool = True,
                 bus_clock: Callable[[], float] | None = None, secoc: SecOC | None = None) -> None:
        self._bus = bus
        self._owns_bus = owns_bus  # False: the caller shuts the wrapped bus down itself
        self.node = node
        self.codec = codec
        self.clock = clock
        self.bus_clock = bus_clock or clock
        self.embedded = embedded
        self.log = log or (lambda s: None)
        self.stats = FaultStats()
        sends = {m.frame_id for m in codec.messages if _sent_by(m, node)}
        self.faults = [f for f in faults if _applies(f, node, codec, sends)]
        self._delayed: list[tuple[float, can.Message]] = []
        self._last_counter: dict[int, int] = {}
        self._frozen: dict[tuple[int, str], float] = {}
        self._tx_attempts: dict[int, int] = {}
        self._noise_t: float | None = None
        self._rng = random.Random(int(next((f.params.get("seed", 0) for f in self.faults if f.kind == "noise"), 0)))
        self._killed = False
        self._down_reported = False
        # The node's dbc.secoc.SecOC: a frame of an authenticated message that a fault alters is
        # signed again, as its sender would have (a sensor fault is a valid frame with a wrong
        # value), and 'stale' re-sends the last freshness value.
        self.secoc = secoc
        super().__init__(channel=getattr(bus, "channel_info", "faulty"))
        self.channel_info = f"{getattr(bus, 'channel_info', bus)} + faults({node})"

    # -- receive ---------------------------------------------------------------------
    def _recv_internal(self, timeout):
        if self._active("busdown") and not self._down_reported:
            # As SocketCAN does: a link going down is reported once to every socket's receive.
            self._down_reported = True
            raise can.CanOperationError("Failed to receive: Network is down (injected)", error_code=errno.ENETDOWN)
        msg = self._bus.recv(timeout)
        if msg is not None and self._active("busdown"):
            self.stats.blocked_rx += 1
            return None, False
        if not self._active("busdown"):
            self._down_reported = False
        return msg, False

    def fileno(self):
        return self._bus.fileno()

    # -- send ------------------------------------------------------------------------
    def _active(self, kind: str, target: str | None = None) -> list[Fault]:
        t = self.bus_clock() if kind in BUS_KINDS else self.clock()
        found = [f for f in self.faults if f.kind == kind and f.active(t) and (target is None or f.target == target)]
        for f in found:
            key = f.describe()
            if key not in self.stats.onset_s:
                self.stats.onset_s[key] = round(self.clock(), 4)  # in the node's own time, for the analysis
        return found

    def send(self, msg, timeout=None):
        t = self.clock()
        self._release(t)
        if self._killed:
            return
        if self._active("kill", self.node):
            self._die(t)
            return
        if self._active("silence", self.node):
            self.stats.dropped += 1
            return
        if self._active("busdown"):
            self.stats.send_failures += 1
            raise can.CanOperationError("bus down (injected)", error_code=errno.ENETDOWN)
        full = self._active("txfull", self.node)
        if full:
            n = self._tx_attempts.get(msg.arbitration_id, 0)
            if n < int(full[0].params.get("fail", 2)):
                self._tx_attempts[msg.arbitration_id] = n + 1
                self.stats.send_failures += 1
                raise can.CanOperationError("Transmit buffer full (injected)", error_code=errno.ENOBUFS)
            self._tx_attempts[msg.arbitration_id] = 0
        self._noise(t)
        m = self.codec.by_id.get(msg.arbitration_id)
        if m is None:
            self._bus.send(msg, timeout)
            return
        data = bytearray(msg.data)
        if self._active("drop", m.name):
            self.stats.dropped += 1
            return
        data = self._signal_faults(m, data, t)
        if self._active("badcrc", m.name) and m.protected:
            data[0] ^= 0xFF
            self.stats.corrupted += 1
        elif self._active("badcrc", m.name) and m.secured:
            data[-1] ^= 0xFF  # the MAC's last byte: the check value of an authenticated frame
            self.stats.corrupted += 1
        if self._active("corrupt", m.name) and len(data) > 1:
            data[1 + self._rng.randrange(len(data) - 1)] ^= 1 << self._rng.randrange(8)
            self.stats.corrupted += 1
        if m.protected:
            c = m.counter(bytes(data))
            if self._active("stale", m.name) and msg.arbitration_id in self._last_counter:
                data = self._with_counter(m, data, self._last_counter[msg.arbitration_id])
                self.stats.corrupted += 1
            else:
                self._last_counter[msg.arbitration_id] = c
        elif m.secured and self.secoc is not None and m.frame_id in self.secoc.tx:
            counter = self.secoc.tx[m.frame_id]
            if self._active("stale", m.name) and msg.arbitration_id in self._last_counter:
                data = bytearray(self.secoc.sign(m, bytes(data), self._last_counter[msg.arbitration_id]))
                self.stats.corrupted += 1
            else:
                self._last_counter[msg.arbitration_id] = counter
        out = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=msg.is_extended_id)
        delay = self._active("delay", m.name)
        if delay:
            self._delayed.append((t + delay[0].params.get("ms", 50.0) / 1000.0, out))
            self.stats.delayed += 1
            return
        self._bus.send(out, timeout)
        if self._active("duplicate", m.name):
            self._bus.send(out, timeout)
            self.stats.duplicated += 1

    def _with_counter(self, m, data: bytearray, counter: int) -> bytearray:
        """The same frame with another alive counter and a CRC that matches it."""
        values = m.decode(bytes(data))
        return bytearray(m.encode(values, counter))

    def _signal_faults(self, m, data: bytearray, t: float) -> bytearray:
        changes = {}
        for f in self.faults:
            if f.kind in SIGNAL_KINDS and f.active(t) and f.target in m.signal_names:
                changes[f.target] = f
                self.stats.onset_s.setdefault(f.describe(), round(t, 4))
        if not changes:
            return data
        values = m.decode(bytes(data))
        counter = m.counter(bytes(data)) if m.protected else 0
        resign = m.secured and self.secoc is not None and m.frame_id in self.secoc.tx
        for name, f in changes.items():
            if f.kind == "nan":
                values[name] = math.nan
            elif f.kind == "jump":
                values[name] = values[name] + f.params.get("delta", 40.0)
            else:  # freeze
                key = (m.frame_id, name)
                if key not in self._frozen:
                    self._frozen[key] = f.params.get("value", values[name])
                values[name] = self._frozen[key]
        self.stats.altered += 1
        if resign and self.secoc is not None:
            return bytearray(self.secoc.sign(m, m.encode(values, counter), self.secoc.tx[m.frame_id]))
        return bytearray(m.encode(values, counter))

    def _release(self, t: float) -> None:
        if not self._delayed:
            return
        due = [x for x in self._delayed if x[0] <= t]
        if due:
            self._delayed = [x for x in self._delayed if x[0] > t]
            for _, msg in due:
                self._bus.send(msg)

    def _noise(self, t: float) -> None:
        faults = self._active("noise")
        t = self.bus_clock()
        if not faults or self.node != "plant":
            self._noise_t = t
            return
        rate = faults[0].params.get("rate", 2000.0)
        if self._noise_t is None or t < self._noise_t:
            self._noise_t = t
            return
        n = int((t - self._noise_t) * rate + 1e-6)
        if n <= 0:
            return
        self._noise_t += n / rate
        rng = self._rng
        for _ in range(n):
            length = rng.randrange(9)
            self._bus.send(can.Message(arbitration_id=rng.randrange(0x800),
                                       data=bytes(rng.randrange(256) for _ in range(length)), is_extended_id=False))
        self.stats.noise += n

    def _die(self, t: float) -> None:
        self.log(f"{self.node}: killed by an injected fault at {t:.2f} s")
        self._killed = True
        if not self.embedded:
            os.kill(os.getpid(), signal.SIGKILL)

    def shutdown(self) -> None:
        if self._owns_bus:
            self._bus.shutdown()
        super().shutdown()


def _sent_by(m, node: str) -> bool:
    return ("EM" in m.senders) == (node == "ecu")


def _applies(f: Fault, node: str, codec, sends: set[int]) -> bool:
    if f.kind in ATTACK_KINDS:
        return False  # the attacker's, never what a node of the rig does to its own frames
    if f.kind in NODE_KINDS:
        return f.target == node
    if f.kind in BUS_KINDS:
        return True
    if f.kind in MESSAGE_KINDS:
        m = codec.by_name.get(f.target)
        return m is not None and m.frame_id in sends
    return any(f.target in m.signal_names for m in codec.messages if m.frame_id in sends)
