"""Writing an MCAP log of the bus off the control thread: ``McapLog``, and ``RecordingError``.

Times are integer nanoseconds. A real-time log's ``log_time`` is the bus
receive time. A lock-step log's (``tick_time=True``) is simulated time: the
run's start epoch + tick x 10 ms for everything that belongs to a tick (the
plant's frames before ``SIM_Sync(k)`` and the sync itself: tick k; the ECU's
answer after it: tick k; its state after step k: tick k); its
``publish_time`` keeps the wall-clock receive time, so bus timing can still be
studied (``mcap_reader.iter_messages(..., publish_time=True)``). Every index
MCAP defines is written (chunk, message, metadata, attachment), so an indexed reader (the
Foxglove app's ``@mcap/core``, the Python ``mcap`` reader's seeking path)
reads every message. The writer thread flushes (finishes the MCAP chunk) at
least once a second, so a recorder that is killed loses at most the last
second; a clean stop writes the summary.

Its own module: the writer is a thread with its queue, its clock of ticks and its
count of losses, which none of the log's readers needs. What it writes (topics,
schemas, records): ``mcap_schema``; its fast path into the ``mcap`` library's
writer: ``mcap_fast``; reading a log back: ``mcap_reader``.
"""

from __future__ import annotations

import io
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any

import orjson
from mcap.writer import CompressionType, IndexType, Writer

from dbc.bus.frames import recv_or_none
from dbc.bus.opening import rx_queue_drops
from dbc.codec import XCP_MESSAGES, default_codec
from dbc.common.errors import EXIT_USAGE, OpenerError
from dbc.common.units import TICK_S
from dbc.lockstep import FLAG_RETRY, HELLO_TICK, read_ack, read_sync
from firmware_py.runtime import EcuSnapshot, state_record
from vehicle_sim.bench.logs.authenticity import LogAuthenticity
from vehicle_sim.bench.logs.losses import MAX_EVIDENCE_S, CounterGaps, tick_ranges
from vehicle_sim.bench.logs.mcap_fast import message_adder
from vehicle_sim.bench.logs.mcap_schema import (
    CALIBRATION_SCHEMA,
    CALIBRATION_TOPIC,
    EVENT_TOPIC,
    FRAME_SCHEMA,
    FRAMES_SCHEMA,
    FRAMES_SCHEMA_NAME,
    LOG_FORMAT,
    LOG_SCHEMA,
    RAW_TOPIC,
    RECORDING_METADATA,
    STATE_TOPIC,
    _choices,
    _message_schema,
    _state_schema,
    decoded_record,
    event_record,
    frame_records,
    frames_json,
)

MAX_TICK_JUMP = round(MAX_EVIDENCE_S / TICK_S)
"""Ticks a SIM_Sync may jump from the last one and still move the recorder's tick (a minute): a
farther one is forged or damaged, counted in ``implausible_syncs``."""
RAW_LAYOUTS = ("tick", "frame")
"""McapLog's ``raw_layout``: tick (format 2), frame (format 1, kept to measure and test against)."""
MAX_TICK_FRAMES = 1024
"""Frames one /can/raw message of this writer holds at most (a tick has about 11; a flood without
syncs is cut into messages of this many)."""
WINDOW_NS = 10_000_000
"""A real-time log's /can/raw message: the frames of one 10 ms window of receive time."""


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
            self._stopped(exc)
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
        """A calibration change (firmware_py.xcp's record), at its tick's time."""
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
                self._stopped(exc)
        self._end()

    def _stopped(self, exc: OSError) -> None:
        """Disk full or gone: recording stops (the run goes on), and the line says why."""
        self.failed = f"recording to {self.path} stopped: {exc.strerror or exc}"

    def _end(self) -> None:
        """After the last item: the frames after the last sync (a run stopped mid-tick), the end of
        the gap count, the losses said, a last flush."""
        if self.failed is not None:
            return
        try:
            self._release(self._t_sim)
            self.gaps.finish()
            self._say_losses()
            self._flush()
        except OSError as exc:
            self._stopped(exc)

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
                self._stopped(exc)
                self.dropped += 1
        self._end()
