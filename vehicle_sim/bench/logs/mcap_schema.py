"""What an MCAP log of the bus holds: its topics, their JSON schemas, and the records written to them.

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

Its own module because three parts of the rig must agree on these names and
shapes and need nothing else of each other: the writer (``mcap_writer.McapLog``),
the live view of a replay (``live.LiveView``, which builds the same records
with ``frame_records`` and ``bus_channels``) and the reader (``mcap_reader``,
which reads /can/raw in either format). How a log's times are chosen:
``mcap_writer``.
"""

from __future__ import annotations

import base64
from dataclasses import fields
from typing import Any

import orjson

from firmware_py.core.signals import Outputs

RAW_TOPIC = "/can/raw"
RECORDING_METADATA = "opener.recording"
"""The metadata record a recorder writes at close: what it recorded and what it knows it lost."""
STATE_TOPIC = "/ecu/state"
EVENT_TOPIC = "/rig/events"
CALIBRATION_TOPIC = "/xcp/calibration"
CALIBRATION_SCHEMA = {
    "title": "opener/CalibrationWrite",
    "description": "a change of the calibration the ECU runs on, made over XCP (firmware_py/xcp.py); the step of "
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
