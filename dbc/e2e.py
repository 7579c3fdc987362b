"""End-to-end protection: CRC-8 SAE J1850 with a data id, and a 4-bit alive counter.

The scheme (chosen among those the project allows): the CRC byte is computed
with CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF;
check value 0x4B over "123456789") over the message's 16-bit data id (low byte
first) followed by every byte of the frame except the CRC byte itself. The
data id never travels on the bus, so a frame that lands on the wrong id - or a
sender with the wrong matrix - fails the check. The alive counter counts
0..15 per message and wraps.

The CRC comes from a library, not from code here: ``fastcrc`` (Rust, 0.07 µs
per frame) where its wheel installs, else the pure-Python ``crc`` package
(10 µs per frame); the tests check both against the published check value and
against each other.
"""

from __future__ import annotations

from typing import Any, Protocol

try:
    from fastcrc.crc8 import sae_j1850 as _crc8

    CRC_BACKEND = "fastcrc"
except ImportError:  # pragma: no cover - platforms without a fastcrc wheel
    from crc import Calculator, Crc8

    _crc8 = Calculator(Crc8.SAEJ1850, optimized=True).checksum  # type: ignore[arg-type,assignment]  # crc's stubs: a Crc8 is its Configuration
    CRC_BACKEND = "crc"

COUNTER_MODULO = 16


def crc8_sae_j1850(data: bytes) -> int:
    return _crc8(data)


def frame_crc(data_id: int, payload_without_crc: bytes) -> int:
    return _crc8(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + payload_without_crc)


def counter_step(previous: int, current: int) -> int:
    """How far the alive counter advanced (1 = the next frame, 0 = repeated)."""
    return (current - previous) % COUNTER_MODULO


# Receiver side ----------------------------------------------------------------------
MAX_DELTA_COUNTER = 3  # up to two lost frames in between: the loss the timeout rides out (3 periods)


class _MessageCodec(Protocol):
    """What a receiver uses of its message's codec: a dbc.codec.MessageCodec, named by its shape
    because dbc.codec imports this module (an import back would be a cycle)."""

    protected: bool
    secured: bool

    def check(self, data: bytes) -> str | None: ...

    def counter(self, data: bytes) -> int: ...


class _Verifier(Protocol):
    """What a receiver uses of the node's dbc.secoc.SecOC (which imports dbc.codec; see above)."""

    # m: the MessageCodec verify takes; Any, as SecOC.verify's MessageCodec is narrower than _MessageCodec
    def verify(self, m: Any, data: bytes, now: float = ...) -> str | None: ...


class E2EReceiver:
    """Checks one message's frames: length, CRC, alive counter (AUTOSAR E2E P1 style).

    ``check(data)`` returns None for a frame to accept, else the reason it is
    rejected as a whole: 'length', 'crc', 'counter_repeat' (the same counter
    again: a stuck sender or a duplicate) or 'counter_jump' (more than
    MAX_DELTA_COUNTER - 1 frames lost, or a sender that restarted). After a
    jump the receiver re-synchronises on that counter, so the next frame in
    sequence is accepted again. An authenticated message (SecOC) is checked by
    the node's ``dbc.secoc.SecOC`` instead: 'bad_mac', 'stale', 'no_session'."""

    __slots__ = ("codec", "last", "rejected", "secoc")

    def __init__(self, codec: _MessageCodec, secoc: _Verifier | None = None) -> None:
        self.codec = codec
        self.secoc = secoc  # dbc.secoc.SecOC: verifies an authenticated (secured) message
        self.last: int | None = None
        self.rejected: dict[str, int] = {}

    def reset(self) -> None:
        self.last = None

    def check(self, data: bytes, now: float = 0.0) -> str | None:
        why = self.codec.check(data)
        if why is None and self.codec.secured:
            # Authenticated: the MAC and the freshness value replace CRC and counter. Without the
            # node's SecOC nothing can verify it, and an unverified frame is never used.
            why = self.secoc.verify(self.codec, data, now) if self.secoc is not None else "no_session"
        elif why is None and self.codec.protected:
            c = self.codec.counter(data)
            if self.last is not None:
                step = counter_step(self.last, c)
                if step == 0:
                    why = "counter_repeat"
                elif step > MAX_DELTA_COUNTER:
                    why = "counter_jump"
                    self.last = c
            if why is None:
                self.last = c
        if why is not None:
            self.rejected[why] = self.rejected.get(why, 0) + 1
        return why
