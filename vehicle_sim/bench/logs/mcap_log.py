"""MCAP logs of the bus: writing off the control thread, reading what survived.

Layout of a log (JSON message encoding, so Foxglove plots any signal):

* ``/can/raw`` - every frame as received, shaped like ROS ``can_msgs/Frame``
  (header.stamp, id, is_rtr, is_extended, is_error, is_fd, dlc, data as base64);
* ``/can/<Message>`` - each frame the DBC knows, decoded to flat signals
  (``/can/INV_F_Status.front_speed_rpm`` in Foxglove's Plot panel), plus
  ``e2e_ok`` where the frame is E2E-protected;
* ``/ecu/state`` - the ECU's internal state after every step;
* ``/rig/events`` - run start and end, recording problems.

log_time is the bus receive time in integer nanoseconds. The writer thread
flushes (finishes the MCAP chunk) at least once a second, so a recorder that
is killed loses at most the last second; a clean stop writes the summary.
"""

from __future__ import annotations

import base64
import io
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import orjson
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from dbc.bus import recv_or_none
from dbc.codec import default_codec
from dbc.errors import EXIT_USAGE, OpenerError
from firmware_py.runtime import state_record

RAW_TOPIC = "/can/raw"
STATE_TOPIC = "/ecu/state"
EVENT_TOPIC = "/rig/events"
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

# After close(), the bus recorder takes what the socket still holds from before the close, for this long at most.
DRAIN_MAX_S = 2.0


class RecordingError(OpenerError, RuntimeError):
    """The log cannot be written; the message is one line."""


def _message_schema(m) -> dict:
    props = {s.name: {"type": "number", "description": s.unit} for s in m.signals}
    if m.protected:
        props["e2e_ok"] = {"type": "boolean"}
    return {"title": m.name, "type": "object", "properties": props}


class McapLog:
    """An MCAP file being written by a background thread. Thread-safe producers."""

    def __init__(self, path: str | Path, codec=None, metadata: dict[str, str] | None = None,
                 flush_interval_s: float = 1.0, bus_name: str = "can0", bus=None, strict: bool = True,
                 on_fail: Callable[[str], None] | None = None, overwrite: bool = False) -> None:
        """With ``bus``, the writer thread itself receives from it (one thread, no
        hand-off per frame); producers may still add states and events.

        A file that cannot be opened raises RecordingError; with ``strict=False``
        (a rig, whose run matters more than its log) the log is *failed* from the
        start instead: everything is counted and dropped, and ``on_fail`` hears
        why - as it does, once, when writing fails later (disk full).

        An existing file is never replaced unless ``overwrite``: the file is created
        with O_EXCL, so two runs can never write the same log (RecordingError, exit 2)."""
        if codec is None:
            codec = default_codec()
        self.path = Path(path)
        self.codec = codec
        self.bus_name = bus_name
        self.flush_interval_s = flush_interval_s
        self._on_fail = on_fail
        self._failed: str | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # O_EXCL for files; a device or a pipe (/dev/null, a FIFO) exists and is written to.
            excl = not overwrite and (self.path.is_file() or not self.path.exists())
            self._fh = open(self.path, "xb" if excl else "wb")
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
        # Chunk indexes only: per-message indexes would be a third of the file (16 uncompressed
        # bytes a message) and no reader here needs them; seeking by chunk still works.
        self._w = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024,
                         index_types=IndexType.CHUNK | IndexType.METADATA)
        self._w.start(profile="", library="opener")
        raw_schema = self._w.register_schema("can_msgs/Frame", "jsonschema", orjson.dumps(FRAME_SCHEMA))
        self._raw = self._w.register_channel(RAW_TOPIC, "json", raw_schema, {"bus": bus_name})
        self._chan: dict[int, int] = {}
        for m in codec.messages:
            sid = self._w.register_schema(m.name, "jsonschema", orjson.dumps(_message_schema(m)))
            self._chan[m.frame_id] = self._w.register_channel(f"/can/{m.name}", "json", sid,
                                                              {"frame_id": hex(m.frame_id)})
        state_schema = self._w.register_schema("opener/EcuState", "jsonschema",
                                               orjson.dumps({"title": "opener/EcuState", "type": "object"}))
        self._state = self._w.register_channel(STATE_TOPIC, "json", state_schema, {})
        ev_schema = self._w.register_schema("opener/Event", "jsonschema",
                                            orjson.dumps({"title": "opener/Event", "type": "object"}))
        self._events = self._w.register_channel(EVENT_TOPIC, "json", ev_schema, {})
        if metadata:
            self._w.add_metadata("opener", {k: str(v) for k, v in metadata.items()})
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
        self._stop_bus = threading.Event()
        self._thread = threading.Thread(target=self._run_bus if bus is not None else self._run, name="mcap-writer",
                                        daemon=True)
        self._closed = False
        self._thread.start()

    @property
    def failed(self) -> str | None:
        """Why recording stopped (one line), or None while it records."""
        return self._failed

    @failed.setter
    def failed(self, why: str | None) -> None:
        first = self._failed is None and why is not None
        self._failed = why
        if first and self._on_fail is not None:
            self._on_fail(why)

    def _flush(self) -> None:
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

    def state(self, t_ns: int, record: dict) -> None:
        self._q.put((1, t_ns, record))

    def event(self, kind: str, **info: Any) -> None:
        self._q.put((2, time.time_ns(), {"event": kind, **info}))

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
    def _write(self, item) -> None:
        kind = item[0]
        w = self._w
        if kind == 0:
            _, t, fid, data, ext, err, fd, rtr = item
            self._seq += 1
            body = {"header": {"stamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "frame_id": self.bus_name},
                    "id": fid, "is_rtr": rtr, "is_extended": ext, "is_error": err, "is_fd": fd, "dlc": len(data),
                    "data": base64.b64encode(data).decode()}
            w.add_message(self._raw, log_time=t, publish_time=t, sequence=self._seq, data=orjson.dumps(body))
            self.frames += 1
            self.frames_by_id[fid] += 1
            m = self.codec.by_id.get(fid)
            if m is not None and not err and not ext:
                try:
                    dec = m.decode(data)
                except Exception:
                    return
                if m.protected:
                    dec["e2e_ok"] = m.check(data) is None
                w.add_message(self._chan[fid], log_time=t, publish_time=t, sequence=self._seq, data=orjson.dumps(dec))
        elif kind == 1:
            _, t, rec = item
            if isinstance(rec, tuple):  # an ECU snapshot (embedded rig): made into a record here, off its thread

                rec = state_record(rec)
            w.add_message(self._state, log_time=t, publish_time=t, sequence=self.states, data=orjson.dumps(rec))
            self.states += 1
        else:
            _, t, rec = item
            w.add_message(self._events, log_time=t, publish_time=t, sequence=0, data=orjson.dumps(rec))

    def _run_bus(self) -> None:
        """Receive from the bus and write, in this one thread; drain queued states between frames.

        After ``close`` it still records what was on the bus before the close (frames the
        socket holds, received earlier than ``close`` was called) until the bus goes quiet
        or a frame from after the close arrives - on a busy bus (a flood) it would never go
        quiet - and for DRAIN_MAX_S at most."""
        bus, q = self._bus, self._q
        last_flush = time.monotonic()
        ended = False
        drain_until = None
        while True:
            msg = recv_or_none(bus, 0.02, self.rx_errors)
            if ended and (msg is None or msg.timestamp > self._close_t or time.monotonic() >= drain_until):
                break  # closed, and the bus has gone quiet (or talks on past the close)
            try:
                if msg is not None:
                    if self.failed is None:
                        self._write((0, int(msg.timestamp * 1e9), msg.arbitration_id, bytes(msg.data),
                                     msg.is_extended_id, msg.is_error_frame, msg.is_fd, msg.is_remote_frame))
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
                    self._flush()
                    last_flush = now
            except OSError as exc:
                self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"
        if self.failed is None:
            try:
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
                    self._flush()
                    last_flush = now
            except OSError as exc:
                # Disk full or gone: stop recording, keep the rig running, say so.
                self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"
                self.dropped += 1
        if self.failed is None:
            try:
                self._flush()
            except OSError as exc:
                self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"


# -- reading ---------------------------------------------------------------------------
class LogError(OpenerError, ValueError):
    """A file that is not a readable MCAP log; the message is one line."""


@dataclass
class ReadReport:
    messages: int = 0
    truncated: bool = False
    where: str = ""
    last_log_time_ns: int | None = None
    first_log_time_ns: int | None = None

    def _where(self, why: str = "") -> str:
        span = ""
        if self.last_log_time_ns is not None and self.first_log_time_ns is not None:
            span = f", {(self.last_log_time_ns - self.first_log_time_ns) / 1e9:.2f} s into the log"
        return f"after {self.messages} messages{span}" + (f" ({why})" if why else "")
    topics: Counter = field(default_factory=Counter)


def iter_messages(path: str | Path, topics: set[str] | None = None, report: ReadReport | None = None
                  ) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time_ns, data) in file order. A file whose writer was killed has
    no summary: everything in its complete chunks is yielded, then ``report``
    says that it was truncated and where."""
    path = Path(path)
    rep = report if report is not None else ReadReport()
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise LogError(f"{path}: cannot read log ({exc.strerror or exc})") from None
    with fh:
        head = fh.read(8)
        if head != b"\x89MCAP0\r\n":
            if len(head) < 8 and b"\x89MCAP0\r\n".startswith(head):
                raise LogError(f"{path}: empty, or cut off before its MCAP header")
            raise LogError(f"{path}: not an MCAP file")
        fh.seek(0)
        channels: dict[int, str] = {}
        try:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id, "?")
                    rep.messages += 1
                    if rep.first_log_time_ns is None:
                        rep.first_log_time_ns = rec.log_time
                    rep.last_log_time_ns = rec.log_time
                    rep.topics[topic] += 1
                    if topics is None or topic in topics:
                        yield topic, rec.log_time, rec.data
        except (McapError, EOFError, ValueError, OSError, Exception) as exc:  # noqa: B014 - any damage ends the read
            rep.truncated = True
            ended = isinstance(exc, EOFError) or type(exc).__name__ in ("EndOfFile", "EOFError")
            rep.where = rep._where("the file ends there" if ended else f"damaged data there: {type(exc).__name__}")
            return
        # A file that ends without its footer (writer killed) ends the stream early.
        if rep.messages and not _has_footer(path):
            rep.truncated = True
            rep.where = rep._where("no footer")


def _has_footer(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            fh.seek(-8, 2)
            return fh.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


def iter_frames(path: str | Path, report: ReadReport | None = None) -> Iterator[tuple[int, int, bytes, dict]]:
    """(log_time_ns, id, data, frame dict) of every raw frame."""
    for _, t, data in iter_messages(path, {RAW_TOPIC}, report):
        d = orjson.loads(data)
        yield t, d["id"], base64.b64decode(d["data"]), d


def read_metadata(path: str | Path) -> dict[str, str]:
    """The rig's metadata record ("opener"), also from a truncated file (streamed)."""
    try:
        with open(path, "rb") as fh:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Metadata) and rec.name == "opener":
                    return dict(rec.metadata)
    except Exception:
        return {}
    return {}
