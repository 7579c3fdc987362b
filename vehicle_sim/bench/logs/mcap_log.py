"""MCAP logs of the bus: writing off the control thread, reading what survived.

Layout of a log (JSON message encoding, a JSON schema for every channel, so
Foxglove plots any signal and checks every message):

* ``/can/raw`` - every frame as received, shaped like ROS ``can_msgs/Frame``
  (header.stamp, header.frame_id = the bus channel, id, is_rtr, is_extended,
  is_error, is_fd, dlc, data as base64);
* ``/can/<Message>`` - each frame the DBC knows, decoded to flat signals
  (``/can/INV_F_Status.front_speed_rpm`` in Foxglove's Plot panel); a signal
  with a value table (``ecu_mode``) carries the table's name (``"normal"``)
  and beside it the number (``ecu_mode_value``, plottable); ``e2e_ok`` where
  the frame is E2E-protected;
* ``/ecu/state`` - the ECU's internal state after every step;
* ``/xcp/calibration`` - (a run with ``--xcp``) every change of the calibration
  the ECU runs on, made over XCP: tick, address, symbol, old and new value, bytes;
* ``/rig/events`` - run start and end, the nodes' own log lines, recording
  problems, as ``foxglove.Log`` (Foxglove's Log panel);
* attachments: the DBC the run used and its calibration files; the metadata
  record ``opener``: project version, their SHA-256, cycle, strategy, mode, ...

Times are integer nanoseconds. A real-time log's ``log_time`` is the bus
receive time. A lock-step log's (``tick_time=True``) is simulated time: the
run's start epoch + tick x 10 ms for everything that belongs to a tick (the
plant's frames before ``SIM_Sync(k)`` and the sync itself: tick k; the ECU's
answer after it: tick k; its state after step k: tick k); its
``publish_time`` keeps the wall-clock receive time, so bus timing can still be
studied (``iter_messages(..., publish_time=True)``). Every index MCAP defines
is written (chunk, message, metadata, attachment), so an indexed reader (the
Foxglove app's ``@mcap/core``, the Python ``mcap`` reader's seeking path)
reads every message. The writer thread flushes (finishes the MCAP chunk) at
least once a second, so a recorder that is killed loses at most the last
second; a clean stop writes the summary.

Reading (``iter_messages``, ``iter_frames``, ``read_metadata``) walks the
records itself rather than through the ``mcap`` library's StreamReader, which
decompresses a chunk into whatever size the file declares: here every length
and size is checked against the file and the caps below first, a chunk is
inflated into a buffer no larger than it declares, and damage ends the read
with what came before it and a ``ReadReport`` that says where and why.
"""

from __future__ import annotations

import base64
import binascii
import io
import os
import queue
import stat
import struct
import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import IO, Any, cast

import orjson
from mcap.records import MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from dbc.bus.frames import recv_or_none
from dbc.bus.opening import rx_queue_drops
from dbc.codec import XCP_MESSAGES, default_codec
from dbc.common.errors import EXIT_USAGE, OpenerError
from dbc.common.units import TICK_S
from dbc.lockstep import FLAG_RETRY, HELLO_TICK, read_ack, read_sync
from firmware_py.core.signals import Outputs
from firmware_py.runtime import EcuSnapshot, state_record
from vehicle_sim.bench.logs.authenticity import LogAuthenticity
from vehicle_sim.bench.logs.losses import MAX_EVIDENCE_S, CounterGaps, tick_ranges

RAW_TOPIC = "/can/raw"
MAX_TICK_JUMP = round(MAX_EVIDENCE_S / TICK_S)
"""Ticks a SIM_Sync may jump from the last one and still move the recorder's tick (a minute): a
farther one is forged or damaged, counted in ``implausible_syncs``."""
RECORDING_METADATA = "opener.recording"
"""The metadata record a recorder writes at close: what it recorded and what it knows it lost."""
STATE_TOPIC = "/ecu/state"
EVENT_TOPIC = "/rig/events"
CALIBRATION_TOPIC = "/xcp/calibration"
CALIBRATION_SCHEMA = {
    "title": "opener/CalibrationWrite",
    "description": "a change of the calibration the ECU runs on, made over XCP (firmware_py/xcp/slave.py); the step of "
                   "'tick' is the first to use it",
    "type": "object",
    "properties": {
        "tick": {"type": "integer", "description": "the first step that uses the new value"},
        "address": {"type": "integer", "description": "the element's address in the ECU's image (the A2L's)"},
        "symbol": {"type": "string", "description": "the A2L characteristic, [i,j] for an element of a curve or map"},
        "old": {"type": ["number", "null"]},
        "new": {"type": ["number", "null"]},
        "data": {"type": "string", "description": "the element's new bytes, hex (little-endian)"},
    },
}
FRAME_SCHEMA = {
    "title": "can_msgs/Frame",
    "type": "object",
    "properties": {
        "header": {"type": "object", "properties": {
            "stamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"}}},
        "id": {"type": "integer"},
        "is_rtr": {"type": "boolean"},
        "is_extended": {"type": "boolean"},
        "is_error": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}

FRAMES_SCHEMA_NAME = "opener/CanFrames"
FRAMES_SCHEMA = {
    "title": FRAMES_SCHEMA_NAME,
    "description": "the frames of one lock-step tick (real time: of one 10 ms window), in bus order; in Foxglove "
                   "/can/raw.frames[:]{id==0x101}.data",
    "type": "object",
    "properties": {
        "header": {"type": "object", "properties": {
            "stamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string", "description": "the bus channel"}}},
        "tick_time": {"type": "boolean", "description": "true: every frame's log time is the message's (lock-step); "
                                                        "false: each frame's receive time t"},
        "frames": {"type": "array", "items": {"type": "object", "properties": {
            "t": {"type": "integer", "description": "ns, the receive time (wall clock)"},
            "id": {"type": "integer"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "is_extended": {"type": "boolean", "description": "present where true, as the other flags"},
            "is_fd": {"type": "boolean"},
            "is_error": {"type": "boolean"},
            "is_rtr": {"type": "boolean"},
            "dlc": {"type": "integer", "description": "present where it is not the data's length (a remote frame)"}}}},
    },
}
LOG_FORMAT = "2"
"""The ``log_format`` of the ``opener`` metadata: 2, /can/raw one ``opener/CanFrames`` message a tick; a log
without it (format 1) has one ``can_msgs/Frame`` message a frame. The readers read both."""
RAW_LAYOUTS = ("tick", "frame")
"""McapLog's ``raw_layout``: tick (format 2), frame (format 1, kept to measure and test against)."""
MAX_TICK_FRAMES = 1024
"""Frames one /can/raw message of this writer holds at most (a tick has about 11; a flood without
syncs is cut into messages of this many)."""
MAX_FRAMES_PER_MESSAGE = 4096
"""Frames a reader takes from one /can/raw message: one that claims more is skipped whole (one rejected)."""
WINDOW_NS = 10_000_000
"""A real-time log's /can/raw message: the frames of one 10 ms window of receive time."""


def frames_json(bus_json: bytes, t: int, tick_time: bool, frames: list) -> bytes:
    """One /can/raw message (``FRAMES_SCHEMA``) of ``frames``: (receive time, id, data, ext, err, fd, rtr)."""
    parts: list[bytes] = []
    add = parts.append
    b64 = base64.b64encode
    for pub, fid, data, ext, err, fd, rtr in frames:
        if ext or err or fd or rtr or type(pub) is not int or type(fid) is not int:
            d: dict[str, Any] = {"t": int(pub), "id": int(fid), "data": b64(data).decode()}
            if ext:
                d["is_extended"] = True
            if fd:
                d["is_fd"] = True
            if err:
                d["is_error"] = True
            if rtr:
                d["is_rtr"] = True
            add(orjson.dumps(d))
        else:
            add(b'{"t":%d,"id":%d,"data":"%s"}' % (pub, fid, b64(data)))
    sec, nsec = divmod(t, 1_000_000_000)
    return b'{"header":{"stamp":{"sec":%d,"nsec":%d},"frame_id":%s},"tick_time":%s,"frames":[%s]}' % (
        sec, nsec, bus_json, b"true" if tick_time else b"false", b",".join(parts))


# After close(), the bus recorder takes what the socket still holds from before the close (a recorder
# that fell behind in an emulated guest may hold seconds of it), for this long at most.
DRAIN_MAX_S = 30.0


class RecordingError(OpenerError, RuntimeError):
    """The log cannot be written; the message is one line."""


TICK_NS = round(TICK_S * 1e9)
MAX_PENDING_FRAMES = 4096
"""Frames a lock-step recorder holds while it waits for the sync that says their tick: a plant sends
about 10 a tick; a node that floods the bus without syncs gets its frames written at the last
tick's time once this many wait (memory stays bounded)."""

_NUMBER = {"type": ["number", "null"]}   # null: a signal's SNA value (decoded as NaN)


def _message_schema(m) -> dict:
    props: dict[str, dict] = {}
    for s in m.signals:
        if s.choices:
            table = ", ".join(f"{int(k)}: {v}" for k, v in sorted(s.choices.items()))
            props[s.name] = {"type": "string", "description": f"value table: {table}"}
            props[s.name + "_value"] = {**_NUMBER, "description": f"{s.name} as a number ({table})"}
        else:
            props[s.name] = {**_NUMBER, "description": s.unit}
    if m.protected:
        props["e2e_ok"] = {"type": "boolean", "description": "the frame's CRC and length check"}
    return {"title": m.name, "type": "object", "properties": props}


def _choices(m) -> tuple[tuple[str, dict[int, str]], ...]:
    return tuple((s.name, {int(k): str(v) for k, v in s.choices.items()}) for s in m.signals if s.choices)


def decoded_record(m, data: bytes, choices=None) -> dict | None:
    """A frame as its /can/<Message> record (value-table names beside their numbers, e2e_ok),
    or None where the DBC cannot decode it. ``choices``: ``_choices(m)``, computed once by a writer."""
    try:
        dec = m.decode(data)
    except Exception:  # noqa: BLE001 - a frame the DBC cannot decode is not decoded, only kept raw
        return None
    for name, table in (choices if choices is not None else _choices(m)):
        v = dec.get(name)
        dec[name + "_value"] = v
        dec[name] = table.get(int(v), str(int(v))) if v == v and v is not None else None
    if m.protected:
        dec["e2e_ok"] = m.check(data) is None
    return dec


def raw_json(bus_name: str, t: int, fid: int, data: bytes, ext: bool, err: bool, fd: bool, rtr: bool) -> bytes:
    """A frame's /can/raw record (can_msgs/Frame as JSON), built as a dict and dumped."""
    body = {"header": {"stamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "frame_id": bus_name},
            "id": fid, "is_rtr": rtr, "is_extended": ext, "is_error": err, "is_fd": fd, "dlc": len(data),
            "data": base64.b64encode(data).decode()}
    return orjson.dumps(body)


_RAW_PARTS: dict[tuple, bytes] = {}
_RAW_PARTS_MAX = 4096   # distinct (bus, id, flags, length); a flood of random ids goes the plain way


def raw_record(bus_name: str, t: int, fid: int, data: bytes, ext: bool = False, err: bool = False, fd: bool = False,
               rtr: bool = False) -> bytes:
    """``raw_json``'s bytes, without building its dicts per frame: all but the time and the data
    is the same for every frame of an id, so it is dumped once (a test checks both agree)."""
    if not (type(t) is int and type(ext) is bool and type(err) is bool and type(fd) is bool and type(rtr) is bool):
        return raw_json(bus_name, t, fid, data, ext, err, fd, rtr)
    key = (bus_name, fid, ext, err, fd, rtr, len(data))
    mid = _RAW_PARTS.get(key)
    if mid is None:
        tail = orjson.dumps({"id": fid, "is_rtr": rtr, "is_extended": ext, "is_error": err, "is_fd": fd,
                             "dlc": len(data), "data": ""})
        mid = b'},"frame_id":' + orjson.dumps(bus_name) + b"}," + tail[1:-3]
        if len(_RAW_PARTS) < _RAW_PARTS_MAX:
            _RAW_PARTS[key] = mid
    sec, nsec = divmod(t, 1_000_000_000)
    return b'{"header":{"stamp":{"sec":%d,"nsec":%d%s"%s"}' % (sec, nsec, mid, base64.b64encode(data))


def frame_records(codec, bus_name: str, t: int, fid: int, data: bytes, ext: bool = False, err: bool = False,
                  fd: bool = False, rtr: bool = False, choices: dict[int, tuple] | None = None,
                  layout: str = "tick") -> tuple[bytes, str | None, bytes | None]:
    """One frame's JSON records at log time ``t``, as a log writes them: its /can/raw record, and the topic
    and record of its /can/<Message> (None, None: an error or extended frame, or one the DBC does not know or
    cannot decode). ``choices``: frame id -> ``_choices(m)``, computed once by a writer. ``layout``: "frame",
    the /can/raw record of format 1 (can_msgs/Frame); "tick", a one-frame ``opener/CanFrames`` message. The
    recorder builds its decoded messages here; the live view of a replay (``live.LiveView``) all of them."""
    raw = raw_record(bus_name, t, fid, data, ext, err, fd, rtr) if layout == "frame" else frames_json(
        orjson.dumps(bus_name), t, False, [(t, fid, data, ext, err, fd, rtr)])
    m = codec.by_id.get(fid)
    if m is None or err or ext:
        return raw, None, None
    dec = decoded_record(m, data, choices[fid] if choices is not None else None)
    if dec is None:
        return raw, None, None
    return raw, f"/can/{m.name}", orjson.dumps(dec)


def bus_channels(codec, layout: str = "tick") -> list[tuple[str, str, dict]]:
    """(topic, schema name, JSON schema) of the channels ``frame_records`` fills: /can/raw, /can/<Message>."""
    raw = (RAW_TOPIC, "can_msgs/Frame", FRAME_SCHEMA) if layout == "frame" else (RAW_TOPIC, FRAMES_SCHEMA_NAME,
                                                                                  FRAMES_SCHEMA)
    return [raw] + [(f"/can/{m.name}", m.name, _message_schema(m)) for m in codec.messages]


def _state_schema() -> dict:
    kinds = {bool: {"type": "boolean"}, int: {"type": "integer"}, float: {"type": "number"}}
    props: dict[str, dict[str, Any]] = {"tick": {"type": "integer", "description": "the step (lock-step: the plant's tick)"},
             "now_s": {"type": "number", "description": "s, the ECU's time"},
             "strategy": {"type": "string", "description": "the ECU design (BM1, BM2, BM13, ...)"}}
    for f in fields(Outputs):
        props[f.name] = dict(kinds[type(f.default)])
    props["split_two_motor"] = {"type": "boolean"}
    props["split_last_switch_s"] = {"type": ["number", "null"], "description": "s, the last split switch (null: none yet)"}
    return {"title": "opener/EcuState", "type": "object", "properties": props}


# foxglove.Log as Foxglove's schemas define it (JSON schema), so the Log panel shows the rig's events.
LOG_SCHEMA = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                                         "nsec": {"type": "integer", "minimum": 0}}},
        "level": {"title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": "UNKNOWN", "const": 0}, {"title": "DEBUG", "const": 1}, {"title": "INFO", "const": 2},
                            {"title": "WARNING", "const": 3}, {"title": "ERROR", "const": 4}, {"title": "FATAL", "const": 5}]},
        "message": {"type": "string"},
        "name": {"type": "string", "description": "the process or node that logged it (rig, ecu, plant)"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
        "event": {"type": "string", "description": "opener: what happened (run-start, ecu, plant, run-end, ...)"},
    },
}
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4


def event_record(t_ns: int, kind: str, info: dict) -> dict:
    """A rig event as foxglove.Log: the message is a node's own line (kind "ecu", "plant"), or the event and its details."""
    text = info.get("line")
    name = kind if kind in ("ecu", "plant") else "rig"
    if not isinstance(text, str):
        text = kind + "".join(f" {k}={v}" for k, v in info.items())
    level = LOG_ERROR if ("error" in info or kind.endswith("stopped")) else (
        LOG_WARNING if name != "rig" and ("warning" in text or "error" in text) else LOG_INFO)
    rest = {k: v for k, v in info.items() if k != "line"}
    return {"timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}, "level": level,
            "message": text, "name": name, "file": "", "line": 0, "event": kind, **rest}


def event_text(rec: dict) -> str:
    """A /rig/events record's text: foxglove.Log's message, or an older log's "line"."""
    text = rec.get("message")
    if not isinstance(text, str):
        text = rec.get("line")
    return text if isinstance(text, str) else ""


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")   # MCAP Message record: opcode, length, channel, sequence, log/publish time
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def message_adder(w: Writer) -> Callable[[int, int, bytes, int, int], None]:
    """``add(channel_id, log_time, data, publish_time, sequence)``: ``Writer.add_message``, made
    cheap. The mcap writer builds a Message dataclass per message and writes it field by field
    through its RecordBuilder (six struct.pack calls and a seek back for the length): about
    30 us of the recorder's 85 us a frame (two messages each), which in the embedded rig the
    control thread waits for (one GIL). This writes the same record with one pack into the
    writer's open chunk, with the same statistics and message index entries - the same file
    byte for byte (tests/bench/test_mcap_writer.py) - and falls back to ``add_message`` on an
    mcap whose writer is laid out otherwise, or one that does not chunk."""
    inner = cast(Any, w)  # the writer's private (name-mangled) state: mcap's types do not declare it
    try:
        stats = inner._Writer__statistics
        chunk = inner._Writer__chunk_builder
        finalize = inner._Writer__finalize_chunk
        chunk_size = inner._Writer__chunk_size
        _ = (chunk.record_writer._buffer.tell, stats.channel_message_counts, chunk.message_indices, chunk.num_messages)
    except AttributeError:
        chunk = None
    if chunk is None:
        def add_public(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
            w.add_message(channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence)
        return add_public
    head = _MESSAGE_HEAD.pack
    counts, indices = stats.channel_message_counts, chunk.message_indices

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0 or log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buf = chunk.record_writer._buffer   # a new one after each chunk
        index = indices.get(channel_id)
        if index is None:
            index = indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        buf.write(head(_MESSAGE_OPCODE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > chunk_size:   # the writer's own test (__maybe_finalize_chunk), without its two calls
            finalize()
    return add


class McapLog:
    """An MCAP file being written by a background thread. Thread-safe producers."""

    def __init__(self, path: str | Path, codec=None, metadata: Mapping[str, object] | None = None,
                 flush_interval_s: float = 1.0, bus_name: str = "can0", bus=None, strict: bool = True,
                 on_fail: Callable[[str], None] | None = None, overwrite: bool = False, tick_time: bool = False,
                 attachments: list[tuple[str, bytes, str]] | None = None, tap=None, xcp: bool = False,
                 on_ack: Callable[[int], None] | None = None, raw_layout: str | None = None,
                 t0_ns: int | None = None, keys=None) -> None:
        """With ``bus``, the writer thread itself receives from it (one thread, no
        hand-off per frame); producers may still add states and events.

        A file that cannot be opened raises RecordingError; with ``strict=False``
        (a rig, whose run matters more than its log) the log is *failed* from the
        start instead: everything is counted and dropped, and ``on_fail`` hears
        why - as it does, once, when writing fails later (disk full).

        An existing file is never replaced unless ``overwrite``: the file is created
        with O_EXCL, so two runs can never write the same log (RecordingError, exit 2).

        ``tick_time``: a lock-step run; log_time is simulated time (the module's
        docstring), publish_time the receive time. ``attachments``: (name, data,
        media type) stored in the file. ``tap``: a live view, told every channel
        (``tap.channel(topic, schema_name, schema)``) and, from the writer thread,
        every message (``tap.message(topic, log_time_ns, json_bytes)``). ``xcp``: the ECU runs an
        XCP slave; its calibration changes get their channel (``calibration``). ``on_ack``: told, from
        the writer thread, the tick of every ``EM_Ack`` as soon as it is in this recorder's hands
        (the lock-step gate of a two-process run: the plant does not run ahead of the recorder).

        Losses are counted as they happen (``losses``): frames the kernel dropped at the bus's
        full receive queue (where the bus reports it) and gaps in the counters of the frames
        recorded (``vehicle_sim.bench.logs.losses``); each second with a loss is an event
        ``frames-lost`` on /rig/events, and the totals are the metadata record
        ``opener.recording`` written at close.

        ``raw_layout``: "tick" (the default; ``$OPENER_LOG_LAYOUT`` where set) writes /can/raw as one
        message a tick (real time: a 10 ms window), "frame" one message a frame, the layout of format 1,
        kept so that both can be measured and compared from the same frames. ``t0_ns``: the run's
        start epoch (default now), for a log rewritten from another's frames.

        ``keys``: the run's SecOC keys (dbc.secoc.KeySet), where the matrix authenticates frames: the
        recorder then follows the run's freshness sessions from the handshakes it records and takes a
        tick, an ack for the gate and a counter only from frames that verify
        (vehicle_sim.bench.logs.authenticity): a third node's forged SIM_Sync on a shared bus moves
        no tick of the log. Every frame is recorded whatever it is. Without keys, frames are
        believed on the matrix's own check."""
        raw_layout = raw_layout or os.environ.get("OPENER_LOG_LAYOUT") or "tick"
        if raw_layout not in RAW_LAYOUTS:
            raise RecordingError(f"log layout {raw_layout!r:.40}: use one of {', '.join(RAW_LAYOUTS)}", EXIT_USAGE)
        self._ticked = raw_layout == "tick"
        if codec is None:
            codec = default_codec()
        self.path = Path(path)
        self.codec = codec
        self.bus_name = bus_name
        self.flush_interval_s = flush_interval_s
        self._on_fail = on_fail
        self._failed: str | None = None
        self._tap = tap
        # O_EXCL for files; a device or a pipe (/dev/null, a FIFO) exists and is written to.
        excl = not overwrite and (self.path.is_file() or not self.path.exists())
        self._fh: IO[bytes]   # the file, or (strict=False) a BytesIO where it cannot be written
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)  # (FileExistsError here: a parent is a file)
            try:
                self._fh = open(self.path, "xb" if excl else "wb")  # noqa: SIM115 - open for the log's life, closed by close()
            except FileExistsError:
                raise RecordingError(f"{self.path} exists: refusing to overwrite a log (choose another file, "
                                     "or add --overwrite)", EXIT_USAGE) from None
        except OSError as exc:
            bad = next((p for p in self.path.parents if p.exists() and not p.is_dir()), None)
            why = f"cannot write log {self.path}: " + (f"{bad} is not a directory" if bad else (exc.strerror or str(exc)))
            if strict:
                raise RecordingError(why) from None
            self._fh = io.BytesIO()  # the writer's records go nowhere; nothing is recorded
            self.failed = f"recording stopped: {why}"
        # Every index: the Foxglove app's reader (@mcap/core's indexed reader) needs the message
        # indexes; they cost about 16 bytes a message uncompressed (docs/rig.md states the size cost).
        self._w = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024,
                         index_types=IndexType.ALL)
        self._w.start(profile="", library="opener")
        self._add_message = message_adder(self._w)
        if self._ticked:
            self._raw = self._channel(RAW_TOPIC, FRAMES_SCHEMA_NAME, FRAMES_SCHEMA, {"bus": bus_name})
        else:
            self._raw = self._channel(RAW_TOPIC, "can_msgs/Frame", FRAME_SCHEMA, {"bus": bus_name})
        self._bus_json = orjson.dumps(bus_name)
        self._batch: list = []      # /can/raw's frames not yet written: (receive time, id, data, flags), of one tick
        self._batch_t = 0           # ... their log time (lock-step), or the window's start (real time)
        self._raw_messages = 0
        self._chan: dict[int, int] = {}
        self._topics: dict[int, str] = {}
        self._choices: dict[int, tuple] = {}
        for m in codec.messages:
            self._choices[m.frame_id] = _choices(m)
            if m.name in XCP_MESSAGES and not xcp:
                continue  # no channel that no message of the run can fill: XCP's frames come only with --xcp
            self._topics[m.frame_id] = f"/can/{m.name}"
            self._chan[m.frame_id] = self._channel(f"/can/{m.name}", m.name, _message_schema(m),
                                                   {"frame_id": hex(m.frame_id)})
        self._state = self._channel(STATE_TOPIC, "opener/EcuState", _state_schema(), {})
        self._events = self._channel(EVENT_TOPIC, "foxglove.Log", LOG_SCHEMA, {})
        self._cal = self._channel(CALIBRATION_TOPIC, "opener/CalibrationWrite", CALIBRATION_SCHEMA, {}) if xcp else None
        self.calibration_writes = 0
        now = time.time_ns()
        try:  # written at once (the others are buffered): a full disk shows here
            for name, data, media_type in attachments or ():
                self._w.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)
            if metadata or self._ticked:
                meta = {k: str(v) for k, v in (metadata or {}).items()}
                if self._ticked:
                    meta["log_format"] = LOG_FORMAT
                self._w.add_metadata("opener", meta)
        except OSError as exc:
            if strict:
                self._fh.close()
                raise RecordingError(f"cannot write log {self.path}: {exc.strerror or exc}") from None
            self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"
        # Simulated time (lock-step): t0 + tick x 10 ms; the plant's frames wait for the sync naming their tick.
        sync = codec.by_name.get("SIM_Sync") if tick_time else None
        self._tick_time = sync is not None
        self._sync_id = sync.frame_id if sync is not None else None
        self._ecu_ids = {m.frame_id for m in codec.messages if "EM" in m.senders}
        # The freshness handshake (dbc.secoc) belongs to no tick: written as it comes, so its three
        # frames keep their bus order (the plant's would otherwise wait for the next sync).
        self._hs_ids = {m.frame_id for m in codec.messages if m.handshake}
        self._t0 = now - now % 1_000_000 if t0_ns is None else t0_ns   # the run's start epoch (whole ms: the ticks read well)
        self._tick: int | None = None
        self._t_sim = self._t0
        self._pending: list = []
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.frames_by_id: Counter = Counter()
        self.frames = 0
        self.flushed_frames = 0  # frames written out by the last successful flush
        self.flushed_states = 0
        self.states = 0
        self.dropped = 0
        self.rx_errors: dict[str, int] = {}  # receive errors (the link went down and up), by kind
        self._seq = 0
        self._bus = bus
        self._on_ack = on_ack
        self._ack_id = codec.by_name["EM_Ack"].frame_id if "EM_Ack" in codec.by_name else None
        self._any_sync_id = codec.by_name["SIM_Sync"].frame_id if "SIM_Sync" in codec.by_name else None
        self.gaps = CounterGaps(codec)
        self._auth = LogAuthenticity(codec, keys) if keys is not None and codec.secured else None
        self._rx_tick: int | None = None      # the last SIM_Sync's tick seen, in either mode
        self._rx_sync_ns = 0                  # ... and when it was received
        self._acked = -1                      # the last tick told to the gate (on_ack)
        self.implausible_syncs = 0            # syncs whose tick jumped too far to be the run's
        self._gaps_said = 0                   # counter-gap frames already told in an event
        self._drops0 = rx_queue_drops(bus) if bus is not None else None
        self.kernel_drops: int | None = None if self._drops0 is None else 0
        self._stop_bus = threading.Event()
        self._thread = threading.Thread(target=self._run_bus if bus is not None else self._run, name="mcap-writer",
                                        daemon=True)
        self._closed = False
        self._thread.start()

    def _channel(self, topic: str, schema_name: str, schema: dict, meta: dict) -> int:
        sid = self._w.register_schema(schema_name, "jsonschema", orjson.dumps(schema))
        if self._tap is not None:
            self._tap.channel(topic, schema_name, schema)
        return self._w.register_channel(topic, "json", sid, meta)

    @property
    def failed(self) -> str | None:
        """Why recording stopped (one line), or None while it records."""
        return self._failed

    @failed.setter
    def failed(self, why: str | None) -> None:
        was_recording = self._failed is None
        self._failed = why
        if was_recording and why is not None and self._on_fail is not None:
            self._on_fail(why)

    def _flush(self) -> None:
        self._write_batch()   # a killed recorder loses at most what came since the last flush, as before
        self._w.flush()
        self.flushed_frames, self.flushed_states = self.frames, self.states  # on the file now (the kernel's at least)

    # -- producers (any thread) ---------------------------------------------------------
    def frame(self, t_ns: int, arbitration_id: int, data: bytes, is_extended: bool = False,
              is_error: bool = False, is_fd: bool = False, is_remote: bool = False) -> None:
        self._q.put((0, t_ns, arbitration_id, bytes(data), is_extended, is_error, is_fd, is_remote))

    def on_message(self, msg) -> None:
        """A python-can message (e.g. from a Notifier)."""
        self.frame(int(msg.timestamp * 1e9), msg.arbitration_id, bytes(msg.data), msg.is_extended_id,
                   msg.is_error_frame, msg.is_fd, msg.is_remote_frame)

    def state(self, t_ns: int, record: dict | EcuSnapshot) -> None:
        self._q.put((1, t_ns, record))

    def event(self, kind: str, **info: Any) -> None:
        self._q.put((2, time.time_ns(), kind, info))

    def calibration(self, record: dict) -> None:
        """A calibration change (firmware_py.xcp.slave's record), at its tick's time."""
        self._q.put((3, time.time_ns(), record))

    def close(self) -> None:
        """Write what is queued, the summary, and close the file."""
        if self._closed:
            return
        self._closed = True
        self._close_t = time.time()  # bus timestamps are epoch seconds: frames after this are not recorded
        self._stop_bus.set()
        self._q.put(None)
        self._thread.join()
        if self.failed is None:
            try:
                self._w.add_metadata(RECORDING_METADATA, {k: (orjson.dumps(v).decode() if isinstance(v, dict) else str(v))
                                                          for k, v in self.losses.items()})
                self._w.finish()
                self._fh.flush()
                self.flushed_frames, self.flushed_states = self.frames, self.states
            except OSError as exc:
                self.failed = f"finishing {self.path}: {exc.strerror or exc}"
        try:
            self._fh.close()
        except OSError as exc:
            if self.failed is None:
                self.failed = f"finishing {self.path}: {exc.strerror or exc}"

    # -- the writer thread -------------------------------------------------------------
    def _add(self, channel: int, topic: str, t: int, pub: int, seq: int, data: bytes) -> None:
        self._add_message(channel, t, data, pub, seq)
        if self._tap is not None:
            self._tap.message(topic, t, data)

    def _write_batch(self) -> None:
        """/can/raw's message of the frames held (format 2): at the tick's log time, published at the
        receive time of its first frame."""
        b = self._batch
        if b:
            self._batch = []
            self._raw_messages += 1
            self._add(self._raw, RAW_TOPIC, self._batch_t, b[0][0], self._raw_messages,
                      frames_json(self._bus_json, self._batch_t, self._tick_time, b))

    def _write_frame(self, t: int, pub: int, fid: int, data: bytes, ext: bool, err: bool, fd: bool, rtr: bool) -> None:
        self._seq += 1
        if self._ticked:
            # One message a tick (lock-step: a log time; real time: a 10 ms window of receive time).
            # The decoded messages below are written at once, so a reader of /can/<Message> sees them as before.
            b = self._batch
            if b and (len(b) >= MAX_TICK_FRAMES or (t != self._batch_t if self._tick_time
                                                    else t // WINDOW_NS != self._batch_t // WINDOW_NS)):
                self._write_batch()
                b = self._batch
            if not b:
                self._batch_t = t
            b.append((pub, fid, data, ext, err, fd, rtr))
            dec = topic = None
            if fid in self._chan and not (err or ext):
                m = self.codec.by_id[fid]
                rec = decoded_record(m, data, self._choices[fid])
                if rec is not None:
                    dec, topic = orjson.dumps(rec), self._topics[fid]
        else:
            raw, topic, dec = frame_records(self.codec, self.bus_name, t, fid, data, ext, err, fd, rtr, self._choices,
                                            "frame")
            self._add(self._raw, RAW_TOPIC, t, pub, self._seq, raw)
        self.frames += 1
        self.frames_by_id[fid] += 1
        # (topic: set with dec)
        if dec is not None and topic is not None and fid in self._chan:   # (an XCP frame in a run without --xcp: /can/raw only)
            self._add(self._chan[fid], topic, t, pub, self._seq, dec)

    def _on_frame(self, pub: int, fid: int, data: bytes, ext: bool = False, err: bool = False, fd: bool = False,
                  rtr: bool = False) -> None:
        """One received frame; in simulated time, the plant's wait for the sync that names their tick."""
        genuine = True
        if not (ext or err or rtr or fd):
            new_session = True
            auth = self._auth
            if auth is not None:
                if fid in self._hs_ids:
                    new_session = auth.on_handshake(fid, data, pub / 1e9)
                elif fid in auth.secured:
                    genuine = auth.genuine(fid, data, pub / 1e9)
            if genuine:
                self._watch(fid, data, pub, new_session)
        if not self._tick_time:
            self._write_frame(pub, pub, fid, data, ext, err, fd, rtr)
            return
        if fid == self._sync_id and not (ext or err) and genuine:
            got = read_sync(self.codec, data)
            if got is not None:
                tick, flags = got
                if tick == HELLO_TICK:
                    if self._tick is not None:  # a new run in the same log: its ticks start after the last
                        self._t0 = self._t_sim + TICK_NS
                        self._tick = None
                    self._t_sim = self._t0
                else:
                    if not flags & FLAG_RETRY or self._tick is None:
                        self._tick = tick
                    self._t_sim = self._t0 + TICK_NS * tick   # a retry: the same tick again
                self._release(self._t_sim)
        elif (fid not in self._ecu_ids and fid not in self._hs_ids) or ext or err:
            self._pending.append((pub, fid, data, ext, err, fd, rtr, genuine))
            if len(self._pending) >= MAX_PENDING_FRAMES:
                self._release(self._t_sim)
            return
        self._write_frame(self._t_sim, pub, fid, data, ext, err, fd, rtr)

    def _watch(self, fid: int, data: bytes, pub: int, new_session: bool = True) -> None:
        """The run's tick, the gate's confirmation and the counters of one frame of the matrix.
        In real time a frame's tick is the last sync's plus its receive time after it (frames
        the kernel timestamped before a stall keep their times); in lock-step, where the wall
        clock says nothing of ticks, the plant's frames before SIM_Sync(k) are tick k's."""
        tick = self._rx_tick
        if fid == self._any_sync_id:
            got = read_sync(self.codec, data)
            if got is not None:
                if got[0] == HELLO_TICK:
                    self.gaps.reset()   # a new run: every sender's counters start anew
                    self._rx_tick = tick = None
                    self._acked = -1
                elif tick is None or abs(got[0] - tick) <= MAX_TICK_JUMP:
                    self._rx_tick = tick = got[0]
                    self._rx_sync_ns = pub
                else:
                    self.implausible_syncs += 1
                    return   # a tick far from the run's (forged, damaged): it moves no tick of the recorder's
        elif fid == self._ack_id:
            if self._on_ack is not None:
                got = read_ack(self.codec, data)
                # Every ack once (a repeat is dropped), whatever its tick: the plant believes none past the
                # tick it has started, so a forged far tick buys at most the window, and a forged one that
                # would hold the gate back (an old or a low tick) cannot keep the genuine ones from it.
                if got is not None and got[0] != self._acked:
                    self._acked = got[0]
                    self._on_ack(got[0])
        elif fid in self._hs_ids:
            if new_session:
                self.gaps.reset(secured_only=True)   # a new freshness session: the secured counters restart
            return
        if self._tick_time:
            # the plant's frames are seen when the sync that names their tick releases them (_release)
            if fid in self._ecu_ids or fid == self._any_sync_id:
                self.gaps.see(fid, data, tick)
        else:
            if tick is not None:
                tick += round((pub - self._rx_sync_ns) / TICK_NS)
            self.gaps.see(fid, data, tick, pub)

    def _say_losses(self) -> None:
        """Once a second (the flush): what was lost since the last time, as one event."""
        info: dict[str, Any] = {}
        if self._drops0 is not None:
            d = rx_queue_drops(self._bus)
            if d is not None and d - self._drops0 > (self.kernel_drops or 0):
                info["kernel_drops"] = d - self._drops0 - (self.kernel_drops or 0)
                self.kernel_drops = d - self._drops0
        if self.gaps.missing > self._gaps_said:
            info["counter_gap_frames"] = self.gaps.missing - self._gaps_said
            self._gaps_said = self.gaps.missing
        if info:
            info["at_tick"] = self._rx_tick
            info["total_kernel_drops"] = self.kernel_drops
            info["total_counter_gap_frames"] = self.gaps.missing
            self._write((2, time.time_ns(), "frames-lost", info))

    @property
    def losses(self) -> dict[str, Any]:
        """What the recording knows it lost (the ``opener.recording`` metadata, as numbers)."""
        g = self.gaps
        by_id = {(self.codec.by_id[f].name if f in self.codec.by_id else hex(f)): n for f, n in sorted(g.by_id.items())}
        return {"kernel_drops": self.kernel_drops, "counter_gap_frames": g.missing, "gap_ticks": g.tick_count,
                "gap_tick_ranges": tick_ranges(g.ticks) if g.ticks else "", "counter_gaps_by_message": by_id,
                "frames": self.frames, "dropped_after_failure": self.dropped, "implausible_syncs": self.implausible_syncs}

    def _release(self, t: int) -> None:
        see, tick = self.gaps.see, self._rx_tick
        for p in self._pending:
            if p[7] and not (p[3] or p[4] or p[5] or p[6]):
                see(p[1], p[2], tick)   # a plant frame, at the tick its sync names
            self._write_frame(t, *p[:7])
        self._pending = []

    def _write(self, item) -> None:
        kind = item[0]
        if kind == 0:
            _, pub, fid, data, ext, err, fd, rtr = item
            self._on_frame(pub, fid, data, ext, err, fd, rtr)
        elif kind == 1:
            _, pub, rec = item
            if isinstance(rec, EcuSnapshot):  # an ECU snapshot (embedded rig): made into a record here, off its thread
                rec = state_record(rec)
            t = pub
            if self._tick_time:
                k = rec.get("tick")
                t = self._t0 + TICK_NS * k if type(k) is int and 0 <= k < HELLO_TICK else self._t_sim
            self._add(self._state, STATE_TOPIC, t, pub, self.states, orjson.dumps(rec))
            self.states += 1
        elif kind == 3:
            _, pub, rec = item
            if self._cal is None:
                return
            k = rec.get("tick")
            t = self._t0 + TICK_NS * k if self._tick_time and type(k) is int and 0 <= k < HELLO_TICK else pub
            self._add(self._cal, CALIBRATION_TOPIC, t, pub, self.calibration_writes, orjson.dumps(rec))
            self.calibration_writes += 1
        else:
            _, pub, kind_, info = item
            t = self._t_sim if self._tick_time else pub
            self._add(self._events, EVENT_TOPIC, t, pub, 0, orjson.dumps(event_record(t, kind_, info)))

    def _run_bus(self) -> None:
        """Receive from the bus and write, in this one thread; drain queued states between frames.

        After ``close`` it still records what was on the bus before the close (frames the
        socket holds, received earlier than ``close`` was called) until the bus goes quiet
        or a frame from after the close arrives - on a busy bus (a flood) it would never go
        quiet - and for DRAIN_MAX_S at most."""
        bus, q = self._bus, self._q
        last_flush = time.monotonic()
        ended = False
        drain_until = 0.0   # read only once ended, which sets it
        while True:
            msg = recv_or_none(bus, 0.02, self.rx_errors)
            if ended and (msg is None or msg.timestamp > self._close_t or time.monotonic() >= drain_until):
                break  # closed, and the bus has gone quiet (or talks on past the close)
            try:
                if msg is not None:
                    if self.failed is None:
                        self._on_frame(int(msg.timestamp * 1e9), msg.arbitration_id, bytes(msg.data),
                                       msg.is_extended_id, msg.is_error_frame, msg.is_fd, msg.is_remote_frame)
                    else:
                        self.dropped += 1
                while True:
                    try:
                        item = q.get_nowait()
                    except queue.Empty:
                        break
                    if item is None:
                        ended = True
                        drain_until = time.monotonic() + DRAIN_MAX_S
                        continue
                    if self.failed is None:
                        self._write(item)
                now = time.monotonic()
                if self.failed is None and now - last_flush >= self.flush_interval_s:
                    self._say_losses()
                    self._flush()
                    last_flush = now
            except OSError as exc:
                self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"
        if self.failed is None:
            try:
                self._release(self._t_sim)  # frames after the last sync (a run stopped mid-tick)
                self.gaps.finish()
                self._say_losses()
                self._flush()
            except OSError as exc:
                self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._q.get(timeout=0.2)
            except queue.Empty:
                item = False
            if item is None:
                break
            if self.failed is not None:
                if item:
                    self.dropped += 1
                continue
            try:
                if item:
                    self._write(item)
                now = time.monotonic()
                if now - last_flush >= self.flush_interval_s:
                    self._say_losses()
                    self._flush()
                    last_flush = now
            except OSError as exc:
                # Disk full or gone: stop recording, keep the rig running, say so.
                self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"
                self.dropped += 1
        if self.failed is None:
            try:
                self._release(self._t_sim)  # frames after the last sync (a run stopped mid-tick)
                self.gaps.finish()
                self._say_losses()
                self._flush()
            except OSError as exc:
                self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"


# -- reading ---------------------------------------------------------------------------
# A log is hostile until checked: every length, size and count in it is bounded before
# anything is allocated from it, and every record consumes bytes of a file whose size is
# known at the start, so a read ends. Records that no reader here needs (schemas, indexes,
# attachments, statistics) are skipped by seeking, whatever size they claim. The caps:

MAX_CHUNK_BYTES = 64 << 20
"""Uncompressed bytes one chunk may declare: 16x the 4 MiB chunks this writer makes (also the
``mcap`` CLI's default); a chunk that declares more is not decompressed."""

MAX_INFLATION = 100
"""Decompressed bytes a whole file may yield, as a multiple of its size (plus one chunk's cap):
the rig's logs inflate 11x (JSON frames, zstd). A bomb spread over many small chunks stops here."""

MAX_RECORD_BYTES = MAX_CHUNK_BYTES + (MAX_CHUNK_BYTES >> 7)
"""A top-level record that is read whole (a chunk): the chunk cap, plus 1/128 for compressed data
that grew (zstd's worst case is far less)."""

MAX_MESSAGE_BYTES = 1 << 20
"""One message on a topic being read: the rig's largest (/ecu/state) is under 2 KB; a larger one
is skipped and counted (``ReadReport.rejected``)."""

MAX_TOPIC_BYTES = 256
"""A channel's topic (ROS 2 allows 255 characters): a channel with a longer one is kept as unknown
("?"). Channel ids are 16-bit, so at most 65536 channels are held (16 MiB at most)."""

MAX_METADATA_BYTES = 1 << 20
"""A metadata record that is read: the rig's is under 1 KB; a larger one is skipped."""

MAX_FRAME_JSON_BYTES = 4096
"""One /can/raw message (JSON): a 64-byte CAN FD frame is about 330 bytes; a larger one is no frame."""

MAX_CAN_ID = 0x1FFFFFFF   # 29 bits: the largest extended identifier
MAX_CAN_DATA = 64         # bytes: a CAN FD frame's largest payload
_MAX_B64_CHARS = 4 * ((MAX_CAN_DATA + 2) // 3)

MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA = 0x02, 0x04, 0x05, 0x06, 0x0C
_HEAD = struct.Struct("<BQ")      # opcode, length
_MSG = struct.Struct("<HIQQ")     # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, compression length
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


class LogError(OpenerError, ValueError):
    """A file that is not a readable MCAP log; the message is one line."""


class _Damage(Exception):  # noqa: N818 - not an error: where a damaged file's reading stops
    """Why a read stops (one line); ``ended``: the file is cut there (its writer was killed)."""

    def __init__(self, why: str, ended: bool = False) -> None:
        super().__init__(why)
        self.ended = ended


@dataclass
class ReadReport:
    """What a read met: every message counted (all topics), and whether and where it stopped early."""

    messages: int = 0
    truncated: bool = False
    where: str = ""
    last_log_time_ns: int | None = None
    first_log_time_ns: int | None = None
    rejected: int = 0          # messages on the topics read that were skipped: not a frame, or over a cap
    rejected_first: str = ""   # why the first one was

    def _where(self, why: str = "") -> str:
        span = ""
        if self.last_log_time_ns is not None and self.first_log_time_ns is not None:
            span = f", {(self.last_log_time_ns - self.first_log_time_ns) / 1e9:.2f} s into the log"
        return f"after {self.messages} messages{span}" + (f" ({why})" if why else "")

    def reject(self, why: str) -> None:
        self.rejected += 1
        if not self.rejected_first:
            self.rejected_first = why

    def rejected_text(self, topic: str = RAW_TOPIC) -> str:
        """One clause for a warning: how many messages were skipped, and why the first was."""
        return f"{self.rejected} message{'s' * (self.rejected != 1)} on {topic} skipped ({self.rejected_first})"
    topics: Counter = field(default_factory=Counter)


def _open_log(path: Path):
    """The open file and its size; LogError for a file that is not an MCAP file at all."""
    fd = -1
    try:
        # O_NONBLOCK: a FIFO given as the log must not block the open; only a regular file is read.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        fh = os.fdopen(fd, "rb")
    except OSError as exc:
        if fd >= 0:
            os.close(fd)
        raise LogError(f"{path}: cannot read log ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fh.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise LogError(f"{path}: cannot read log (not a regular file)")
        head = fh.read(8)
    except OSError as exc:
        fh.close()
        raise LogError(f"{path}: cannot read log ({exc.strerror or exc})") from None
    except LogError:
        fh.close()
        raise
    if head != MAGIC:
        fh.close()
        if len(head) < 8 and MAGIC.startswith(head):
            raise LogError(f"{path}: empty, or cut off before its MCAP header")
        raise LogError(f"{path}: not an MCAP file")
    return fh, st.st_size


def _exact(fh, n: int) -> bytes:
    data = fh.read(n)
    if len(data) != n:
        raise _Damage("the file ends there", ended=True)  # it shrank while being read
    return data


def _top_records(fh, size: int) -> Iterator[tuple[int, int]]:
    """(opcode, length) of each top-level record, the file positioned at its body; the caller reads
    or skips what it wants, this seeks to the next record. Ends after the footer and closing magic."""
    pos = 8
    while True:
        if size - pos < _HEAD.size:
            raise _Damage("the file ends there", ended=True)
        fh.seek(pos)
        opcode, length = _HEAD.unpack(_exact(fh, _HEAD.size))
        body = pos + _HEAD.size
        if length > size - body:
            raise _Damage("the file ends there", ended=True)
        if opcode == 0:
            raise _Damage("a record with opcode 0 (reserved: zeroed or overwritten bytes)")
        yield opcode, length
        pos = body + length
        if opcode == _OP_FOOTER:
            fh.seek(pos)
            if fh.read(8) != MAGIC:
                raise _Damage("no MCAP magic after the footer")
            return


def _channel(buf, off: int, end: int, channels: dict[int, str]) -> None:
    """A channel record's id and topic (the rest of it, schema and metadata, is not needed)."""
    if end - off < 8 or len(buf) - off < 8:
        raise _Damage("a channel record cut short")
    cid = buf[off] | buf[off + 1] << 8
    (n,) = _U32.unpack_from(buf, off + 4)
    off += 8
    if n > end - off:
        raise _Damage("a channel topic runs past its record")
    topic = "?"
    if n <= MAX_TOPIC_BYTES and off + n <= len(buf):
        try:
            topic = bytes(buf[off:off + n]).decode("utf-8")
        except UnicodeDecodeError:
            pass
    channels[cid] = topic


def _inflate(body: bytes, budget: int) -> memoryview | bytes:
    """A chunk record's records, decompressed with the output bounded by what the chunk
    declares (which is itself capped): a chunk that lies about its size, or a bomb, is damage."""
    if len(body) < _CHUNK.size:
        raise _Damage("a chunk record cut short")
    _, _, usize, crc, clen = _CHUNK.unpack_from(body, 0)
    off = _CHUNK.size
    if clen > 32 or len(body) - off < clen + 8:
        raise _Damage("a chunk record with a broken compression field")
    comp = bytes(body[off:off + clen])
    off += clen
    (rlen,) = _U64.unpack_from(body, off)
    off += 8
    if rlen > len(body) - off:
        raise _Damage("a chunk whose data runs past its record")
    data = memoryview(body)[off:off + rlen]
    if usize > MAX_CHUNK_BYTES:
        raise _Damage(f"a chunk declares {usize} bytes uncompressed, over the cap of {MAX_CHUNK_BYTES}")
    if usize > budget:
        raise _Damage(f"the chunks inflate to more than {MAX_INFLATION}x the file's size (a decompression bomb?)")
    if comp == b"":
        out = bytes(data)  # bytes, not a view: a message is then one slice of it
    elif comp == b"zstd":
        out = _unzstd(data, usize)
    elif comp == b"lz4":
        out = _unlz4(data, usize)
    else:
        raise _Damage(f"a chunk compressed with {comp.decode('ascii', 'replace')!r}, which this reader does not know")
    if len(out) > usize:
        raise _Damage(f"a chunk that inflates to more than the {usize} bytes it declares")
    if len(out) < usize:
        raise _Damage(f"a chunk that inflates to {len(out)} bytes, not the {usize} it declares")
    if crc and zlib.crc32(out) != crc:
        raise _Damage("a chunk whose CRC does not match its data")
    return out


def _unzstd(data, usize: int) -> bytes:
    """At most ``usize + 1`` bytes of a zstd frame (one more than declared shows a lie)."""
    import zstandard

    dctx = zstandard.ZstdDecompressor(max_window_size=MAX_CHUNK_BYTES)  # a frame may not ask for a bigger window
    pieces: list[bytes] = []
    got = 0
    try:
        with dctx.stream_reader(data, read_across_frames=False) as r:
            while got <= usize:
                piece = r.read(usize + 1 - got)
                if not piece:
                    break
                pieces.append(piece)
                got += len(piece)
    except zstandard.ZstdError as exc:
        raise _Damage(f"a chunk that does not decompress (zstd: {exc})") from None
    return pieces[0] if len(pieces) == 1 else b"".join(pieces)


def _unlz4(data, usize: int) -> bytes:
    """At most ``usize + 1`` bytes of an LZ4 frame."""
    try:
        import lz4.frame
    except ImportError:
        raise _Damage("a chunk compressed with lz4, which is not installed here") from None
    try:
        return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=usize + 1)
    except RuntimeError as exc:
        raise _Damage(f"a chunk that does not decompress (lz4: {exc})") from None


def _count(rep: ReadReport, topic: str, t: int) -> None:
    rep.messages += 1
    if rep.first_log_time_ns is None:
        rep.first_log_time_ns = t
    rep.last_log_time_ns = t
    rep.topics[topic] += 1


def _chunk_messages(buf, channels: dict[int, str], topics: set[str] | None, rep: ReadReport, publish: bool = False
                    ) -> Iterator[tuple[str, int, bytes]]:
    """The messages of one decompressed chunk, in order; its channels go into ``channels``."""
    # This is the loop every reader spends its time in (a full NEDC log: 2.6 million records):
    # the counts are kept per channel id in locals and handed to ``rep`` when a channel record
    # may rename a topic, and when the chunk ends, is damaged, or its reader stops.
    off, end = 0, len(buf)
    head, msg = _HEAD.unpack_from, _MSG.unpack_from
    hsize, msize = _HEAD.size, _MSG.size
    per_cid: dict[int, int] = {}
    wanted: dict[int, str | None] = {}   # channel id -> its topic where it is read, None where not
    first = last = None

    def hand_over() -> None:
        for cid, n in per_cid.items():
            rep.topics[channels.get(cid, "?")] += n
            rep.messages += n
        per_cid.clear()
        if first is not None and rep.first_log_time_ns is None:
            rep.first_log_time_ns = first
        if last is not None:
            rep.last_log_time_ns = last

    try:
        while off < end:
            if end - off < hsize:
                raise _Damage("a record cut short inside a chunk")
            opcode, length = head(buf, off)
            off += hsize
            if length > end - off:
                raise _Damage("a record runs past the end of its chunk")
            if opcode == _OP_MESSAGE:
                if length < msize:
                    raise _Damage("a message record cut short")
                cid, _, t, pub = msg(buf, off)
                if first is None:
                    first = t
                last = t
                per_cid[cid] = per_cid.get(cid, 0) + 1
                try:
                    topic = wanted[cid]
                except KeyError:
                    topic = channels.get(cid, "?")
                    topic = wanted[cid] = topic if topics is None or topic in topics else None
                if topic is not None:
                    if length - msize > MAX_MESSAGE_BYTES:
                        rep.reject(f"a message of {length - msize} bytes, over the cap of {MAX_MESSAGE_BYTES}")
                    else:
                        yield topic, pub if publish else t, buf[off + msize:off + length]
            elif opcode == 0:  # reserved: also what a chunk of zeros (the cheapest bomb) is made of
                raise _Damage("a record with opcode 0 inside a chunk (reserved: zeroed or overwritten bytes)")
            elif opcode == _OP_CHANNEL:
                hand_over()   # counted under the topic each message had when it came
                _channel(buf, off, off + length, channels)
                wanted.clear()
            off += length
    finally:
        hand_over()


def iter_messages(path: str | Path, topics: set[str] | None = None, report: ReadReport | None = None,
                  publish_time: bool = False) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) in file order (``publish_time``: the message's publish time
    instead, a lock-step log's receive time; ``report`` counts log times). A file whose writer was killed has
    no summary: everything in its complete chunks is yielded, then ``report``
    says that it was truncated and where. Damage (a broken record, a chunk over a
    cap) ends the read the same way, naming what was wrong."""
    path = Path(path)
    rep = report if report is not None else ReadReport()
    fh, size = _open_log(path)
    channels: dict[int, str] = {}
    budget = MAX_CHUNK_BYTES + MAX_INFLATION * size
    with fh:
        try:
            for opcode, length in _top_records(fh, size):
                if opcode == _OP_CHUNK:
                    if length > MAX_RECORD_BYTES:
                        raise _Damage(f"a chunk record of {length} bytes, over the cap of {MAX_RECORD_BYTES}")
                    records = _inflate(_exact(fh, length), budget)
                    budget -= len(records)
                    yield from _chunk_messages(records, channels, topics, rep, publish_time)
                elif opcode == _OP_MESSAGE:
                    if length < _MSG.size:
                        raise _Damage("a message record cut short")
                    cid, _, t, pub = _MSG.unpack(_exact(fh, _MSG.size))
                    topic = channels.get(cid, "?")
                    _count(rep, topic, t)
                    if topics is None or topic in topics:
                        n = length - _MSG.size
                        if n > MAX_MESSAGE_BYTES:
                            rep.reject(f"a message of {n} bytes, over the cap of {MAX_MESSAGE_BYTES}")
                        else:
                            yield topic, pub if publish_time else t, _exact(fh, n)
                elif opcode == _OP_CHANNEL:
                    _channel(fh.read(min(length, 8 + MAX_TOPIC_BYTES)), 0, length, channels)
        except (_Damage, struct.error, OSError) as exc:
            rep.truncated = True
            ended = isinstance(exc, _Damage) and exc.ended
            why = exc if isinstance(exc, _Damage) else f"{type(exc).__name__}: {exc}"
            rep.where = rep._where("the file ends there" if ended else f"damaged data there: {why}")


def parse_frame(data: bytes) -> tuple[int, bytes, dict] | str:
    """A /can/raw message (JSON, shaped like can_msgs/Frame) as (id, data, frame dict), or why it is not one.
    ``data`` is base64 (this writer's, and ROS's JSON) or a list of byte values."""
    if len(data) > MAX_FRAME_JSON_BYTES:
        return f"{len(data)} bytes, more than a frame's {MAX_FRAME_JSON_BYTES}"
    try:
        d = orjson.loads(data)
    except orjson.JSONDecodeError:
        return "not JSON"
    if not isinstance(d, dict):
        return "not a JSON object"
    fid = d.get("id")
    if type(fid) is not int or not 0 <= fid <= MAX_CAN_ID:
        return f"id {fid!r:.40} is not a CAN identifier"
    raw = d.get("data")
    if isinstance(raw, str):
        if len(raw) > _MAX_B64_CHARS:
            return f"data longer than {MAX_CAN_DATA} bytes"
        try:  # base64.b64decode(raw, validate=True), without its two Python-level calls a frame
            payload = binascii.a2b_base64(raw, strict_mode=True)
        except (binascii.Error, ValueError):
            return "data is not base64"
    elif isinstance(raw, list) and len(raw) <= MAX_CAN_DATA and all(type(b) is int and 0 <= b <= 255 for b in raw):
        payload = bytes(raw)
    elif isinstance(raw, list):
        return f"data is not a list of at most {MAX_CAN_DATA} byte values"
    else:
        return "data is neither base64 nor a list of bytes"
    if len(payload) > MAX_CAN_DATA:
        return f"data longer than {MAX_CAN_DATA} bytes"
    dlc = d.get("dlc")
    if dlc is not None and (type(dlc) is not int or not 0 <= dlc <= MAX_CAN_DATA):
        return f"dlc {dlc!r:.40} is not a length"
    return fid, payload, d


def iter_frames(path: str | Path, report: ReadReport | None = None, topic: str = RAW_TOPIC,
                publish_time: bool = False) -> Iterator[tuple[int, int, bytes, dict]]:
    """(log_time_ns, id, data, frame dict) of every raw frame, in file order, of either format: one
    ``can_msgs/Frame`` a message (format 1) or a tick's frames a message (format 2, ``FRAMES_SCHEMA``;
    a frame's log time is its message's in a lock-step log, its receive time otherwise). ``publish_time``:
    the receive time instead (see iter_messages). A message or a frame that is not a CAN frame
    (``parse_frame``) is skipped and counted in ``report.rejected``, as is a message of more than
    MAX_FRAMES_PER_MESSAGE frames."""
    rep = report if report is not None else ReadReport()
    a2b, b64_error = binascii.a2b_base64, (binascii.Error, ValueError)
    # (t: the record's publish time with ``publish_time``, which in format 2 each frame has itself)
    for _, t, data in iter_messages(path, {topic}, rep, publish_time):
        if b'"frames"' not in data:   # format 1: one frame a message
            got = parse_frame(data)
            if isinstance(got, str):
                rep.reject(got)
                continue
            yield (t, *got)   # (id, data, frame dict)
            continue
        # Format 2: the frames of a tick. Each is checked as parse_frame checks a frame of format 1;
        # one that fails is skipped and counted, the others of its message are read.
        frames = _tick_message(data)
        if isinstance(frames, str):
            rep.reject(frames)
            continue
        header, tick_time = frames[0], frames[1]
        for f in frames[2]:
            if f.__class__ is not dict:
                rep.reject("a frame that is not a JSON object")
                continue
            fid, raw, pub = f.get("id"), f.get("data"), f.get("t")
            if fid.__class__ is not int or not 0 <= fid <= MAX_CAN_ID:
                rep.reject(f"id {fid!r:.40} is not a CAN identifier")
                continue
            if pub.__class__ is not int or not 0 <= pub < 1 << 64:
                rep.reject(f"receive time {pub!r:.40} is not a time in ns")
                continue
            if raw.__class__ is not str or len(raw) > _MAX_B64_CHARS:
                rep.reject("data is not base64 of at most 64 bytes")
                continue
            try:
                payload = a2b(raw, strict_mode=True)
            except b64_error:
                rep.reject("data is not base64")
                continue
            if len(payload) > MAX_CAN_DATA:
                rep.reject(f"data longer than {MAX_CAN_DATA} bytes")
                continue
            dlc = f.get("dlc")
            if dlc is not None and (type(dlc) is not int or not 0 <= dlc <= MAX_CAN_DATA):
                rep.reject(f"dlc {dlc!r:.40} is not a length")
                continue
            f["header"] = header   # the bus, where a frame of format 1 has it
            yield (pub if publish_time or not tick_time else t), fid, payload, f


def _tick_message(data: bytes) -> tuple[Any, bool, list] | str:
    """A /can/raw message of format 2 as (header, tick_time, frames), or why it is not one."""
    if len(data) > MAX_MESSAGE_BYTES:
        return f"{len(data)} bytes, over the cap of {MAX_MESSAGE_BYTES}"
    try:
        d = orjson.loads(data)
    except orjson.JSONDecodeError:
        return "not JSON"
    if d.__class__ is not dict:
        return "not a JSON object"
    frames = d.get("frames")
    if frames.__class__ is not list:
        return "frames is not a list"
    if len(frames) > MAX_FRAMES_PER_MESSAGE:
        return f"a message of {len(frames)} frames, over the cap of {MAX_FRAMES_PER_MESSAGE}"
    tick_time = d.get("tick_time", False)
    if tick_time.__class__ is not bool:
        return "tick_time is not true or false"
    header = d.get("header")
    return (header if header.__class__ is dict else {}), tick_time, frames


def read_metadata(path: str | Path, name: str = "opener") -> dict[str, str]:
    """The rig's metadata record ("opener"; or ``name``, e.g. RECORDING_METADATA), also from a
    truncated file; {} where there is none (or the file cannot be read: its readers say why).
    Chunks are skipped, not decompressed."""
    try:
        fh, size = _open_log(Path(path))
    except LogError:
        return {}
    with fh:
        try:
            for opcode, length in _top_records(fh, size):
                if opcode == _OP_METADATA and length <= MAX_METADATA_BYTES:
                    meta = _metadata(_exact(fh, length), name)
                    if meta is not None:
                        return meta
        except (_Damage, struct.error, OSError):
            pass
    return {}


def _metadata(buf: bytes, want: str = "opener") -> dict[str, str] | None:
    """The key-value pairs of a metadata record named ``want``, else None."""
    def string(off: int, end: int) -> tuple[str, int]:
        if end - off < 4:
            raise _Damage("a metadata record cut short")
        (n,) = _U32.unpack_from(buf, off)
        off += 4
        if n > end - off:
            raise _Damage("a metadata string runs past its record")
        try:
            return buf[off:off + n].decode("utf-8"), off + n
        except UnicodeDecodeError:
            raise _Damage("a metadata string that is not UTF-8") from None

    name, off = string(0, len(buf))
    if name != want:
        return None
    if len(buf) - off < 4:
        raise _Damage("a metadata record cut short")
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise _Damage("a metadata map runs past its record")
    meta: dict[str, str] = {}
    while off < end:
        k, off = string(off, end)
        v, off = string(off, end)
        meta[k] = v
    return meta
