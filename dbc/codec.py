"""A fast codec compiled from the DBC (via cantools), with E2E and 'not available' values.

cantools parses the DBC and stays the reference (the tests check that both
encode and decode alike); this module turns each little-endian message into a
few integer shifts and masks, two to three times cheaper per frame than
cantools' generic path (docs/rig.md), which matters at 100 frames a second
per node in lock-step.

* encode: physical value -> raw = round((v - offset) / scale), saturated to
  the signal's range; NaN -> the signal's GenSigSNA raw value where it has one;
  alive counter and CRC filled in for E2E-protected messages.
* decode: raw -> physical, the SNA raw value -> NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from dbc import e2e, load_database

CRC_SIGNAL = "e2e_crc"
COUNTER_SIGNAL = "e2e_counter"


@dataclass(frozen=True)
class SignalSpec:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    sna: int | None
    unit: str
    choices: dict | None

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1


class MessageCodec:
    __slots__ = ("frame_id", "name", "length", "cycle_time_ms", "senders", "signals", "data_id",
                 "protected", "_enc", "_dec", "_crc_mask", "_counter_shift", "signal_names", "is_extended")

    def __init__(self, msg) -> None:
        self.frame_id = msg.frame_id
        self.is_extended = msg.is_extended_frame
        self.name = msg.name
        self.length = msg.length
        self.cycle_time_ms = msg.cycle_time or 0
        self.senders = tuple(msg.senders)
        specs = []
        for s in msg.signals:
            if s.byte_order != "little_endian" or s.is_float or s.is_multiplexer or s.multiplexer_ids:
                raise ValueError(f"{msg.name}.{s.name}: only little-endian integer signals are supported by the fast codec")
            sna = s.dbc.attributes["GenSigSNA"].value if (s.dbc and "GenSigSNA" in s.dbc.attributes) else None
            specs.append(SignalSpec(s.name, s.start, s.length, s.is_signed, float(s.scale), float(s.offset),
                                    sna, s.unit or "", dict(s.choices) if s.choices else None))
        self.signals = tuple(specs)
        self.signal_names = tuple(s.name for s in specs)
        attrs = msg.dbc.attributes if msg.dbc else {}
        data_id = attrs["E2EDataId"].value if "E2EDataId" in attrs else 0
        names = set(self.signal_names)
        self.protected = bool(data_id) and CRC_SIGNAL in names and COUNTER_SIGNAL in names
        self.data_id = data_id if self.protected else None
        if self.protected:
            crc = next(s for s in specs if s.name == CRC_SIGNAL)
            if crc.start != 0 or crc.length != 8:
                raise ValueError(f"{msg.name}: {CRC_SIGNAL} must be byte 0")
            cnt = next(s for s in specs if s.name == COUNTER_SIGNAL)
            self._counter_shift = cnt.start
        else:
            self._counter_shift = 0
        # (name, start, mask, signed, scale, offset, raw_min, raw_max, sna, sign_bit)
        self._enc = tuple(
            (s.name, s.start, (1 << s.length) - 1, s.signed, s.scale, s.offset, s.raw_min, s.raw_max, s.sna)
            for s in specs if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL) or not self.protected)
        self._dec = tuple(
            (s.name, s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.signed else 0, s.scale, s.offset, s.sna)
            for s in specs)

    def encode(self, values: Mapping[str, float], counter: int = 0) -> bytes:
        word = 0
        for name, start, mask, _signed, scale, offset, lo, hi, sna in self._enc:
            v = values.get(name, 0.0)
            if v is None or v != v:
                bits = sna if sna is not None else 0
            else:
                if v is True or v is False:
                    v = 1.0 if v else 0.0
                raw = int(math.floor((v - offset) / scale + 0.5))
                raw = lo if raw < lo else (hi if raw > hi else raw)
                bits = raw & mask
                if sna is not None and bits == sna:  # a real value must never read as 'not available'
                    raw = raw - 1 if raw > lo else raw + 1
                    bits = raw & mask
            word |= bits << start
        if self.protected:
            word |= (counter % e2e.COUNTER_MODULO) << self._counter_shift
            body = word.to_bytes(self.length, "little")
            return bytes((e2e.frame_crc(self.data_id, body[1:]),)) + body[1:]
        return word.to_bytes(self.length, "little")

    def decode(self, data: bytes) -> dict[str, float]:
        word = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, sign_bit, scale, offset, sna in self._dec:
            bits = (word >> start) & mask
            if sna is not None and bits == sna:
                out[name] = math.nan
                continue
            if sign_bit and bits & sign_bit:
                bits -= mask + 1
            out[name] = bits * scale + offset
        return out

    def counter(self, data: bytes) -> int:
        return (data[self._counter_shift // 8] >> (self._counter_shift % 8)) & 0xF

    def check(self, data: bytes) -> str | None:
        """None when the frame is intact, else why not ('length' or 'crc')."""
        if len(data) != self.length:
            return "length"
        if self.protected and data[0] != e2e.frame_crc(self.data_id, bytes(data[1:])):
            return "crc"
        return None


class Codec:
    """Every message of a database, by id and by name."""

    def __init__(self, db) -> None:
        self.db = db
        self.messages = tuple(MessageCodec(m) for m in db.messages)
        self.by_id = {m.frame_id: m for m in self.messages}
        self.by_name = {m.name: m for m in self.messages}

    def __getitem__(self, name: str) -> MessageCodec:
        return self.by_name[name]

_DEFAULT: Codec | None = None


def default_codec() -> Codec:
    """The codec of the shipped opener.dbc (loaded once)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Codec(load_database())
    return _DEFAULT
