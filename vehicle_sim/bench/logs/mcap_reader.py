"""Reading MCAP logs of the bus, which are hostile until checked.

``iter_messages``, ``iter_frames`` (either /can/raw format), ``parse_frame``
and ``read_metadata`` walk the records themselves rather than through the
``mcap`` library's StreamReader, which decompresses a chunk into whatever size
the file declares: here every length and size is checked against the file and
the caps below first, a chunk is inflated into a buffer no larger than it
declares, and damage ends the read with what came before it and a
``ReadReport`` that says where and why. A file that is no MCAP log at all is a
``LogError``.

Its own module: every reader of a log (replay, export, the tick walker, the
studies, the fault matrix, python-can's ``.mcap`` reader) needs this and none
of the writer's thread. What the topics and records are: ``mcap_schema``.
"""

from __future__ import annotations

import binascii
import os
import stat
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

from dbc.common.errors import OpenerError
from vehicle_sim.bench.logs.mcap_schema import RAW_TOPIC

# A log is hostile until checked: every length, size and count in it is bounded before
# anything is allocated from it, and every record consumes bytes of a file whose size is
# known at the start, so a read ends. Records that no reader here needs (schemas, indexes,
# attachments, statistics) are skipped by seeking, whatever size they claim. The caps:

MAX_CHUNK_BYTES = 64 << 20
"""Uncompressed bytes one chunk may declare: 16x the 4 MiB chunks the rig's writer makes (also the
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
MAX_FRAMES_PER_MESSAGE = 4096
"""Frames a reader takes from one /can/raw message: one that claims more is skipped whole (one rejected)."""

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
    ``data`` is base64 (the rig's writer's, and ROS's JSON) or a list of byte values."""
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
