"""A fast codec compiled from the DBC (via cantools), with E2E and 'not available' values.

cantools parses the DBC and stays the reference (the tests check that both
encode and decode alike); this module turns each message into a few integer
shifts and masks, two to three times cheaper per frame than cantools' generic
path (docs/rig.md), which matters at 100 frames a second per node in
lock-step.

* encode: physical value -> raw = round((v - offset) / scale), saturated to
  the signal's range; NaN -> the signal's GenSigSNA raw value where it has one;
  alive counter and CRC filled in for E2E-protected messages.
* decode: raw -> physical, the SNA raw value -> NaN.

Both byte orders: little-endian (Intel) signals are shifts of the frame read
as one little-endian integer; big-endian (Motorola) signals, shifts of the
same frame read as a big-endian integer (a message with no Motorola signal
never reads the second). Tested bit-exact against cantools on random values.

What the codec cannot use is refused when it is built, in one line naming the
message and the signal (``DbcError``): float and multiplexed signals, frames
longer than classic CAN's 8 bytes, extended (29-bit) ids, signals outside the
frame or overlapping, a scale of 0 or a non-finite scale, offset, minimum or
maximum (or a minimum above the maximum), a GenSigSNA outside the signal's raw
range, a GenMsgCycleTime outside 0..65535 ms, two messages with one id or one
name, and an E2E layout that does not hold together: a message with an
``e2e_crc`` or ``e2e_counter`` signal is protected, needs both (the CRC byte 0,
the counter 4 bits in one byte) and an ``E2EDataId`` (1..65535, one per
message); an ``E2EDataId`` without those signals is refused too.
A message with ``secoc_fv`` and ``secoc_mac`` is *secured* (dbc.secoc): it
needs both, laid out as SecOC profile 1 on 8 bytes (the authentic signals in
bytes 0..3, the freshness byte 4, the 24-bit MAC bytes 5..7), a
``SecOCDataId`` (1..65535, one per message), and no E2E signals (the MAC and
the freshness value do their work). A message with ``fv_kind``, ``fv_nonce``
and ``secoc_mac`` is a freshness handshake message (its own SecOCDataId).

``check_rig`` then checks a codec against what the rig's two nodes use by
name (``RIG_MESSAGES``), before either starts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dbc import CLASSIC_CAN_MAX_BYTES, MAX_SIGNAL_BITS, DbcError, e2e, load_database, shown

if TYPE_CHECKING:  # for the annotations only: cantools costs ~0.4 s to import (dbc.load_database defers it)
    from cantools.database.can import Database, Message, Signal
    from cantools.database.namedsignalvalue import NamedSignalValue

CRC_SIGNAL = "e2e_crc"
COUNTER_SIGNAL = "e2e_counter"
E2E_SIGNALS = (CRC_SIGNAL, COUNTER_SIGNAL)
FV_SIGNAL = "secoc_fv"        # the freshness value's low bits (SecOC: the truncated freshness value)
MAC_SIGNAL = "secoc_mac"      # the truncated AES-128 CMAC
KIND_SIGNAL = "fv_kind"       # handshake messages: request / response / confirm / hint
NONCE_SIGNAL = "fv_nonce"     # handshake messages: the sender's fresh random number
SECOC_SIGNALS = (FV_SIGNAL, MAC_SIGNAL)
# SecOC profile 1 ("24Bit-CMAC-8Bit-FV") on a classic 8-byte frame: 4 authentic bytes, 1 + 3 bytes of security.
SECURED_LENGTH = 8
AUTHENTIC_BYTES = 4
MAX_DATA_ID = 0xFFFF          # the data id enters the CRC as two bytes
MAX_CYCLE_TIME_MS = 0xFFFF    # GenMsgCycleTime's range in opener.dbc (BA_DEF_ ... INT 0 65535)
MAX_STANDARD_ID = 0x7FF       # 11-bit identifiers: the rig sends standard frames only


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
    choices: dict[int, str | NamedSignalValue] | None
    byte_order: str = "little_endian"

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1


def _v(x: object) -> str:
    """A value read from the DBC, for a one-line message (a 400-digit number is cut short; one of
    more than 4300 digits, which repr() refuses to write, is named by its size)."""
    if isinstance(x, int) and not isinstance(x, bool) and x.bit_length() > 128:
        return f"{'-' if x < 0 else ''}<a {int(x.bit_length() * 0.30103) + 1}-digit number>"
    r = repr(x)
    return r if len(r) <= 40 else r[:40] + "..."


def _finite(x: object) -> bool:
    """A number a float can hold (an int of 400 digits cannot)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _as_int(x: object) -> int | None:
    """x as an int when it is an integral number, else None."""
    if isinstance(x, bool):
        return None
    if isinstance(x, int):
        return x
    if isinstance(x, float) and math.isfinite(x) and x.is_integer():
        return int(x)
    return None


def _attr(obj: Message | Signal, name: str) -> Any:
    # the ignore: getattr has checked that obj.dbc is not None, and mypy does not narrow through getattr
    attrs = obj.dbc.attributes if getattr(obj, "dbc", None) else {}  # type: ignore[union-attr]
    return attrs[name].value if name in attrs else None


def _shift(s: Signal, length_bytes: int) -> int:
    """Where the signal's least significant bit sits: in the frame read as a little-endian
    integer (Intel signals) or as a big-endian one (Motorola). Negative: outside the frame."""
    if s.byte_order == "little_endian":
        return s.start if s.start + s.length <= 8 * length_bytes else -1
    msb = 8 * (s.start // 8) + 7 - s.start % 8     # counted from the first byte's top bit
    return 8 * length_bytes - msb - s.length


def _bits(s: Signal, shift: int, length_bytes: int) -> int:
    """The frame bits a signal occupies, as a mask over the little-endian frame integer."""
    mask = ((1 << s.length) - 1) << shift
    if s.byte_order == "little_endian":
        return mask
    return int.from_bytes(mask.to_bytes(length_bytes, "big"), "little")


def _one_byte_lsb(s: Signal, length_bytes: int) -> int | None:
    """Bit position (little-endian frame numbering) of a signal's LSB when it lies in one byte."""
    if s.byte_order == "little_endian":
        lsb = s.start
        return lsb if lsb % 8 + s.length <= 8 and s.start + s.length <= 8 * length_bytes else None
    lsb = s.start - s.length + 1      # Motorola inside one byte: the same bits, MSB at start
    return lsb if lsb >= 0 and lsb // 8 == s.start // 8 and s.start < 8 * length_bytes else None


class MessageCodec:
    __slots__ = (
        "_counter_shift",
        "_crc_mask",
        "_dec",
        "_enc",
        "_motorola",
        "cycle_time_ms",
        "data_id",
        "frame_id",
        "handshake",
        "is_extended",
        "length",
        "name",
        "protected",
        "sec_data_id",
        "sec_id_bytes",
        "secured",
        "senders",
        "signal_names",
        "signals",
    )

    def __init__(self, msg: Message) -> None:
        self.frame_id = msg.frame_id
        self.is_extended = msg.is_extended_frame
        self.name = msg.name
        self.length = msg.length
        where = f"message {shown(msg.name)}"
        if self.is_extended:
            raise DbcError(f"{where}: extended (29-bit) frame id {msg.frame_id:#x}: the rig sends standard "
                           f"11-bit ids only (0 to {MAX_STANDARD_ID:#x})")
        if not isinstance(self.frame_id, int) or not 0 <= self.frame_id <= MAX_STANDARD_ID:
            raise DbcError(f"{where}: frame id {_v(self.frame_id)} is not a standard 11-bit id")
        if getattr(msg, "is_fd", False) or not 0 <= self.length <= CLASSIC_CAN_MAX_BYTES:
            raise DbcError(f"{where}: {_v(self.length)} bytes long: the rig runs classic CAN, 0 to "
                           f"{CLASSIC_CAN_MAX_BYTES} bytes a frame (CAN FD is not supported)")
        cycle = msg.cycle_time or 0
        c = _as_int(cycle)
        if c is None or not 0 <= c <= MAX_CYCLE_TIME_MS:
            raise DbcError(f"{where}: GenMsgCycleTime {_v(cycle)} is not a whole number of ms in 0..{MAX_CYCLE_TIME_MS}")
        self.cycle_time_ms = c
        self.senders = tuple(msg.senders)
        specs = []
        shifts = []
        used = 0
        names: set[str] = set()
        for s in msg.signals:
            specs.append(self._signal(msg, s))
            sw = f"{where}, signal {shown(s.name)}"
            if s.name in names:
                raise DbcError(f"{sw}: a second signal of that name")
            names.add(s.name)
            shift = _shift(s, self.length)
            if shift < 0 or s.start < 0:
                raise DbcError(f"{sw}: bits outside the {self.length}-byte frame (start bit {_v(s.start)}, "
                               f"{_v(s.length)} bits, {s.byte_order.replace('_', '-')})")
            bits = _bits(s, shift, self.length)
            if bits & used:
                raise DbcError(f"{sw}: overlaps another signal of the message")
            used |= bits
            shifts.append(shift)
        self.signals = tuple(specs)
        self.signal_names = tuple(s.name for s in specs)
        self._motorola = any(s.byte_order != "little_endian" for s in specs)
        raw_id = _attr(msg, "E2EDataId")
        data_id = _as_int(raw_id) if raw_id is not None else 0
        layout = [n for n in E2E_SIGNALS if n in names]
        if data_id is None or not 0 <= data_id <= MAX_DATA_ID:
            raise DbcError(f"{where}: E2EDataId {_v(raw_id)} is not a 16-bit data id (1..{MAX_DATA_ID})")
        if layout and len(layout) < 2:
            missing = next(n for n in E2E_SIGNALS if n not in names)
            raise DbcError(f"{where}: an E2E layout needs both {CRC_SIGNAL} and {COUNTER_SIGNAL}; {missing} is missing")
        if layout and not data_id:
            raise DbcError(f"{where}: has {CRC_SIGNAL}/{COUNTER_SIGNAL} signals but no E2EDataId: the frame "
                           f"would go unprotected (give it BA_ \"E2EDataId\" BO_ {msg.frame_id} <1..{MAX_DATA_ID}>;)")
        if data_id and not layout:
            raise DbcError(f"{where}: E2EDataId {data_id} but no {CRC_SIGNAL}/{COUNTER_SIGNAL} signals to carry "
                           "the protection")
        self.protected = bool(layout)
        self.data_id = data_id if self.protected else None
        self.secured, self.handshake, self.sec_data_id = self._secoc_layout(msg, names, layout)
        # the SecOCDataId as the MAC's input starts with it (b"" for a message not authenticated)
        self.sec_id_bytes = self.sec_data_id.to_bytes(2, "big") if self.sec_data_id is not None else b""
        self._counter_shift = 0
        if self.protected:
            crc = next(s for s in msg.signals if s.name == CRC_SIGNAL)
            if _one_byte_lsb(crc, self.length) != 0 or crc.length != 8 or crc.is_signed:
                raise DbcError(f"{where}: {CRC_SIGNAL} must be byte 0 (8 unsigned bits)")
            cnt = next(s for s in msg.signals if s.name == COUNTER_SIGNAL)
            lsb = _one_byte_lsb(cnt, self.length)
            if lsb is None or cnt.length != 4 or cnt.is_signed:
                raise DbcError(f"{where}: {COUNTER_SIGNAL} must be 4 unsigned bits inside one byte "
                               f"(the alive counter counts 0..{e2e.COUNTER_MODULO - 1})")
            for sp in specs:
                if sp.name in E2E_SIGNALS and (sp.scale != 1.0 or sp.offset != 0.0 or sp.sna is not None):
                    raise DbcError(f"{where}: {sp.name} must be a raw value (scale 1, offset 0, no GenSigSNA)")
            self._counter_shift = lsb
        # (name, shift, mask, signed, scale, offset, raw_min, raw_max, sna[, motorola])
        enc: list[tuple[Any, ...]] = [(s.name, sh, (1 << s.length) - 1, s.signed, s.scale, s.offset, s.raw_min, s.raw_max, s.sna,
                s.byte_order != "little_endian")
               for s, sh in zip(specs, shifts) if s.name not in E2E_SIGNALS or not self.protected]
        dec: list[tuple[Any, ...]] = [(s.name, sh, (1 << s.length) - 1, (1 << (s.length - 1)) if s.signed else 0, s.scale,
                             s.offset, s.sna, s.byte_order != "little_endian")
                            for s, sh in zip(specs, shifts)]
        if not self._motorola:  # the plain Intel path keeps its tuples as they always were
            enc = [e[:-1] for e in enc]
            dec = [d[:-1] for d in dec]
        # the tuples of either path (their length depends on _motorola)
        self._enc: tuple[tuple[Any, ...], ...] = tuple(enc)
        self._dec: tuple[tuple[Any, ...], ...] = tuple(dec)

    def _secoc_layout(self, msg: Message, names: set[str], e2e_layout: list[str]) -> tuple[bool, bool, int | None]:
        """(secured, handshake, SecOCDataId) of a message, or DbcError for a layout dbc.secoc cannot use."""
        where = f"message {shown(msg.name)}"
        raw_id = _attr(msg, "SecOCDataId")
        sec_id = _as_int(raw_id) if raw_id is not None else 0
        if sec_id is None or not 0 <= sec_id <= MAX_DATA_ID:
            raise DbcError(f"{where}: SecOCDataId {_v(raw_id)} is not a 16-bit data id (1..{MAX_DATA_ID})")
        has_fv, has_mac = FV_SIGNAL in names, MAC_SIGNAL in names
        handshake = KIND_SIGNAL in names and NONCE_SIGNAL in names and has_mac and not has_fv
        secured = has_fv or has_mac
        if not secured and not sec_id:
            return False, False, None
        if not secured:
            raise DbcError(f"{where}: SecOCDataId {sec_id} but no {FV_SIGNAL}/{MAC_SIGNAL} signals to carry the "
                           "authentication")
        if not has_mac or (not has_fv and not handshake):
            missing = MAC_SIGNAL if not has_mac else FV_SIGNAL
            raise DbcError(f"{where}: a secured layout needs both {FV_SIGNAL} and {MAC_SIGNAL}; {missing} is missing")
        if not sec_id:
            raise DbcError(f"{where}: has {FV_SIGNAL}/{MAC_SIGNAL} signals but no SecOCDataId: the frame would go "
                           f"unauthenticated (give it BA_ \"SecOCDataId\" BO_ {msg.frame_id} <1..{MAX_DATA_ID}>;)")
        if e2e_layout:
            raise DbcError(f"{where}: secured (SecOC) and E2E-protected at once: the MAC and the freshness value "
                           f"replace {CRC_SIGNAL}/{COUNTER_SIGNAL}, and 8 bytes do not hold both")
        if self.length != SECURED_LENGTH:
            raise DbcError(f"{where}: a secured message is {SECURED_LENGTH} bytes (SecOC profile 1: "
                           f"{AUTHENTIC_BYTES} authentic bytes, the freshness byte, 3 MAC bytes), not {self.length}")
        want = {FV_SIGNAL: (32, 8), MAC_SIGNAL: (40, 24)}
        if handshake:
            want.pop(FV_SIGNAL)
            want.update({KIND_SIGNAL: (0, 8), NONCE_SIGNAL: (8, 32)})
        for s in msg.signals:
            if s.name in want:
                start, length = want[s.name]
                if (s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset) != (start, length, "little_endian",
                                                                                         False, 1, 0):
                    raise DbcError(f"{where}: {s.name} must be the raw unsigned little-endian bits {start}|{length} "
                                   "(SecOC profile 1 layout)")
            elif s.byte_order != "little_endian" or s.start + s.length > 8 * AUTHENTIC_BYTES:
                raise DbcError(f"{where}, signal {shown(s.name)}: a secured message carries its signals in the "
                               f"{AUTHENTIC_BYTES} authentic bytes (bits 0..{8 * AUTHENTIC_BYTES - 1}, little-endian)")
        return not handshake, handshake, sec_id

    @staticmethod
    def _signal(msg: Message, s: Signal) -> SignalSpec:
        sw = f"message {shown(msg.name)}, signal {shown(s.name)}"
        if s.is_float:
            raise DbcError(f"{sw}: float signals are not supported by the rig's codec (integer signals only)")
        if s.is_multiplexer or s.multiplexer_ids:
            raise DbcError(f"{sw}: multiplexed signals are not supported by the rig's codec")
        if s.byte_order not in ("little_endian", "big_endian"):
            raise DbcError(f"{sw}: unknown byte order {_v(s.byte_order)}")
        if not isinstance(s.length, int) or not 1 <= s.length <= MAX_SIGNAL_BITS:
            raise DbcError(f"{sw}: {_v(s.length)} bits: a signal has 1 to {MAX_SIGNAL_BITS} bits")
        if not _finite(s.scale) or s.scale == 0:
            raise DbcError(f"{sw}: scale {_v(s.scale)}: a scale must be a finite number other than 0")
        if not _finite(s.offset):
            raise DbcError(f"{sw}: offset {_v(s.offset)} is not a finite number")
        for what, v in (("minimum", s.minimum), ("maximum", s.maximum)):
            if v is not None and not _finite(v):
                raise DbcError(f"{sw}: {what} {_v(v)} is not a finite number")
        if s.minimum is not None and s.maximum is not None and s.minimum > s.maximum:
            raise DbcError(f"{sw}: minimum {s.minimum:g} is above maximum {s.maximum:g}")
        scale, offset = float(s.scale), float(s.offset)
        lo = -(1 << (s.length - 1)) if s.is_signed else 0
        hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        if not (math.isfinite(lo * scale + offset) and math.isfinite(hi * scale + offset)):
            raise DbcError(f"{sw}: scale {scale:g} and offset {offset:g} put the physical range beyond floating point")
        sna = _attr(s, "GenSigSNA")
        if sna is not None:
            v = _as_int(sna)
            if v is None or not 0 <= v < (1 << s.length):
                raise DbcError(f"{sw}: GenSigSNA {_v(sna)} is not a raw value of the signal's {s.length} bits "
                               f"(0..{(1 << s.length) - 1})")
            sna = v
        return SignalSpec(s.name, s.start, s.length, s.is_signed, scale, offset, sna, s.unit or "",
                          dict(s.choices) if s.choices else None, s.byte_order)

    def encode(self, values: Mapping[str, float], counter: int = 0) -> bytes:
        if self._motorola:
            word = self._encode_words(values)
        else:
            word = 0
            for name, start, mask, _signed, scale, offset, lo, hi, sna in self._enc:
                v = values.get(name, 0.0)
                if v is None or v != v:
                    bits = sna if sna is not None else 0
                else:
                    if v is True or v is False:
                        v = 1.0 if v else 0.0
                    try:
                        raw = int(math.floor((v - offset) / scale + 0.5))
                    except OverflowError:  # +-inf, or beyond floating point: saturated like any large value
                        raw = hi if (v - offset) / scale > 0 else lo
                    raw = lo if raw < lo else (hi if raw > hi else raw)
                    bits = raw & mask
                    if sna is not None and bits == sna:  # a real value must never read as 'not available'
                        raw = raw - 1 if raw > lo else raw + 1
                        bits = raw & mask
                word |= bits << start
        if self.protected:
            word |= (counter % e2e.COUNTER_MODULO) << self._counter_shift
            body = word.to_bytes(self.length, "little")
            return bytes((e2e.frame_crc(self.data_id or 0, body[1:]),)) + body[1:]
        return word.to_bytes(self.length, "little")

    def _encode_words(self, values: Mapping[str, float]) -> int:
        """A message with Motorola signals: the frame as a little-endian integer."""
        word = word_be = 0
        for name, start, mask, _signed, scale, offset, lo, hi, sna, motorola in self._enc:
            v = values.get(name, 0.0)
            if v is None or v != v:
                bits = sna if sna is not None else 0
            else:
                if v is True or v is False:
                    v = 1.0 if v else 0.0
                try:
                    raw = int(math.floor((v - offset) / scale + 0.5))
                except OverflowError:
                    raw = hi if (v - offset) / scale > 0 else lo
                raw = lo if raw < lo else (hi if raw > hi else raw)
                bits = raw & mask
                if sna is not None and bits == sna:
                    raw = raw - 1 if raw > lo else raw + 1
                    bits = raw & mask
            if motorola:
                word_be |= bits << start
            else:
                word |= bits << start
        return word | int.from_bytes(word_be.to_bytes(self.length, "big"), "little")

    def decode(self, data: bytes) -> dict[str, float]:
        if self._motorola:
            return self._decode_words(data)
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

    def _decode_words(self, data: bytes) -> dict[str, float]:
        data = bytes(data[:self.length]).ljust(self.length, b"\0")  # Motorola bits count from the frame's end
        words = (int.from_bytes(data, "little"), int.from_bytes(data, "big"))
        out = {}
        for name, start, mask, sign_bit, scale, offset, sna, motorola in self._dec:
            bits = (words[motorola] >> start) & mask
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
        if self.protected and data[0] != e2e.frame_crc(self.data_id or 0, bytes(data[1:])):
            return "crc"
        return None


class Codec:
    """Every message of a database, by id and by name."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.messages = tuple(MessageCodec(m) for m in db.messages)
        self.by_id: dict[int, MessageCodec] = {}
        self.by_name: dict[str, MessageCodec] = {}
        data_ids: dict[int, str] = {}
        sec_ids: dict[int, str] = {}
        for m in self.messages:
            if m.frame_id in self.by_id:
                raise DbcError(f"messages {shown(self.by_id[m.frame_id].name)} and {shown(m.name)} have the same frame id "
                               f"{m.frame_id:#x}")
            if m.name in self.by_name:
                raise DbcError(f"two messages are named {shown(m.name)} (frame ids {self.by_name[m.name].frame_id:#x} "
                               f"and {m.frame_id:#x})")
            if m.data_id is not None:
                if m.data_id in data_ids:
                    raise DbcError(f"messages {shown(data_ids[m.data_id])} and {shown(m.name)} have the same E2EDataId "
                                   f"{m.data_id}: a frame on the wrong id would pass the CRC")
                data_ids[m.data_id] = m.name
            if m.sec_data_id is not None:
                if m.sec_data_id in sec_ids:
                    raise DbcError(f"messages {shown(sec_ids[m.sec_data_id])} and {shown(m.name)} have the same "
                                   f"SecOCDataId {m.sec_data_id}: a frame copied to the other id would verify")
                sec_ids[m.sec_data_id] = m.name
            self.by_id[m.frame_id] = m
            self.by_name[m.name] = m

    def __getitem__(self, name: str) -> MessageCodec:
        return self.by_name[name]

    @property
    def protected(self) -> bool:
        """Whether any message carries E2E protection or authentication."""
        return any(m.protected or m.secured for m in self.messages)

    @property
    def secured(self) -> bool:
        """Whether any message is authenticated (SecOC)."""
        return any(m.secured for m in self.messages)


def load_codec(path: str | Path | None = None) -> Codec:
    """The codec of a DBC file (None: the shipped opener.dbc); DbcError naming the file."""
    if path is None:
        return default_codec()
    db = load_database(path)
    try:
        return Codec(db)
    except DbcError as exc:
        raise DbcError(f"{path}: {exc}") from None


# -- what the rig uses by name -----------------------------------------------------------
# The nodes of opener.dbc that are the plant (vehicle_sim.node.can_node.PLANT_NODES, kept equal by a
# test), and the energy manager.
RIG_PLANT_NODES = ("VEHICLE", "INV_F", "INV_R", "BMS", "ESP", "CLUTCH")
RIG_EM_NODE = "EM"
XCP_MESSAGES = ("XCP_Cmd", "XCP_Res")
"""XCP on CAN (firmware_py/xcp/slave.py): a calibration tool's commands and the EM's answers and DAQ data. On
demand, not cyclic; no input of the EM's step and no output of it: the rig's readers of ticks leave them out."""

# Message -> (who sends it, the signals the rig's code reads or writes by name). "plant": a plant
# node sends it and the EM does not (the ECU's inputs: firmware_py.core.signals.Inputs and the
# supervision calibration's messages); "em": the EM sends it and no plant node does (the plant reads
# these signals: vehicle_sim.node.can_node); "sim": the lock-step tick, sent by the plant's master
# loop itself, by neither (dbc.lockstep).
RIG_MESSAGES: dict[str, tuple[str, tuple[str, ...]]] = {
    "SIM_Sync": ("sim", ("tick", "sync_flags")),
    "EM_Ack": ("em", ("tick", "ecu_mode")),
    "EM_TorqueCmd": ("em", ("torque_cmd_front_nm", "torque_cmd_rear_nm", "front_clutch_close", "sync_request")),
    "EM_Status": ("em", ("u_f", "torque_demand_nm")),
    "VEH_Pedals": ("plant", ("accel_pedal_pct", "brake_pedal_pct")),
    "VEH_Dynamics": ("plant", ("vehicle_speed_kmh", "road_grade_pct", "ambient_c")),
    "INV_F_Status": ("plant", ("front_speed_rpm", "front_torque_nm", "front_dc_current_a", "front_motor_state")),
    "INV_R_Status": ("plant", ("rear_speed_rpm", "rear_torque_nm", "rear_dc_current_a", "rear_motor_state")),
    "INV_F_Temps": ("plant", ("front_stator_c", "front_rotor_c")),
    "INV_R_Temps": ("plant", ("rear_stator_c", "rear_rotor_c")),
    "BMS_Status": ("plant", ("battery_voltage_v", "battery_current_a", "battery_soc_pct")),
    "BMS_Limits": ("plant", ("discharge_limit_kw", "charge_limit_kw")),
    "CLU_Status": ("plant", ("clutch_state", "rear_clutch_closed")),
    "ESP_Brake": ("plant", ("brake_decel_request_ms2", "regen_request_nm", "friction_brake_active")),
}
# Values the lock-step protocol must carry exactly (dbc.lockstep: HELLO_TICK is 0xFFFFFF).
_EXACT = {("SIM_Sync", "tick"): (0, 1, 15, 16, 1 << 23, 0xFFFFFF), ("EM_Ack", "tick"): (0, 1, 15, 16, 1 << 23, 0xFFFFFF),
          ("SIM_Sync", "sync_flags"): (0, 1, 2, 3), ("EM_Ack", "ecu_mode"): (0, 1, 2, 3)}


def check_rig(codec: Codec) -> list[str]:
    """Refuse (DbcError, one line) a codec the rig's two nodes cannot run on: a message or signal
    of RIG_MESSAGES missing, sent by the wrong side, or a lock-step value it cannot carry.
    Returns the warnings worth a line on stderr (no E2E protection anywhere, no authentication)."""
    missing = [n for n in RIG_MESSAGES if n not in codec.by_name]
    if missing:
        raise DbcError(f"the rig needs the messages {', '.join(RIG_MESSAGES)}; missing: {', '.join(missing)}")
    for name, (side, signals) in RIG_MESSAGES.items():
        m = codec[name]
        lacking = [s for s in signals if s not in m.signal_names]
        if lacking:
            raise DbcError(f"message {name}: the rig needs its signals {', '.join(signals)}; missing: {', '.join(lacking)}")
        em = RIG_EM_NODE in m.senders
        plant = bool(set(m.senders) & set(RIG_PLANT_NODES))
        ok = {"sim": not em and not plant, "em": em and not plant, "plant": plant and not em}[side]
        if not ok:
            who = {"sim": "neither the EM nor a plant node (the plant's master loop sends it itself)",
                   "em": "the EM, and no plant node", "plant": f"a plant node ({', '.join(RIG_PLANT_NODES)}), not the EM"}
            raise DbcError(f"message {name} is sent by {shown(', '.join(m.senders)) or 'no node'}: the rig needs it sent "
                           f"by {who[side]}")
    for (name, sig), values in _EXACT.items():
        m = codec[name]
        for v in values:
            got = m.decode(m.encode({sig: v}, 0)).get(sig)
            if got != v:
                raise DbcError(f"message {name}, signal {sig}: carries {v} as {_v(got)}; the lock-step protocol needs "
                               f"{', '.join(str(x) for x in values)} exactly")
    if not codec.protected:
        return ["the DBC has no E2E-protected message (no e2e_crc/e2e_counter with an E2EDataId): frames are "
                "checked by length only"]
    if not codec.secured:
        return ["the DBC authenticates no message (no secoc_fv/secoc_mac with a SecOCDataId): any node on the bus "
                "can command torque"]
    return []


def load_rig_codec(path: str | Path | None = None) -> tuple[Codec, list[str]]:
    """load_codec + check_rig: the codec both nodes run on and the warnings to print."""
    codec = load_codec(path)
    try:
        return codec, check_rig(codec)
    except DbcError as exc:
        raise DbcError(f"{path or 'dbc/opener.dbc'}: {exc}") from None


_DEFAULT: Codec | None = None


def default_codec() -> Codec:
    """The codec of the shipped opener.dbc (loaded once)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Codec(load_database())
    return _DEFAULT
