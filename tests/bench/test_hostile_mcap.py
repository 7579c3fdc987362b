"""Hostile MCAP logs: everything that reads a recorded log (iter_messages / iter_frames /
read_metadata, split_ticks, replay, the track analysis, python-can's ``.mcap`` reader).

The property for every reader: it returns what the file validly holds (plus a warning) or
raises the project's error (an OpenerError, one line); nothing else escapes, no allocation
follows a size read from the file unchecked, and a read ends. Decompression bombs and huge
values are also run in a child process under RLIMIT_AS, so an unbounded allocation is a
failure here, not a machine out of memory."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import resource
import struct
import subprocess
import sys
import tempfile
import time
import tracemalloc
from functools import cache
from pathlib import Path

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, IndexType, Writer

from dbc.codec import default_codec
from dbc.common.errors import OpenerError
from dbc.lockstep import FLAG_STOP, HELLO_TICK, sync_data
from vehicle_sim.bench.logs import mcap_reader as mr
from vehicle_sim.bench.logs import mcap_schema as ms
from vehicle_sim.bench.logs.mcap_can import McapReader
from vehicle_sim.bench.logs.replay import replay_lockstep, replay_realtime
from vehicle_sim.bench.logs.ticks import MAX_RUN_S, split_ticks
from vehicle_sim.bench.studies import track_analysis as ta
from vehicle_sim.commands import main

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap"
CODEC = default_codec()
RAW = ms.RAW_TOPIC
MEM_CAP = 3 << 29   # 1.5 GiB of address space for the child processes (an idle one uses ~0.2 GiB)
PROPS = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# -- building logs -------------------------------------------------------------------------
def frame_json(t: int, fid: int, data: bytes) -> bytes:
    """A /can/raw message exactly as McapLog writes it."""
    return orjson.dumps({"header": {"stamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "frame_id": "can0"},
                         "id": fid, "is_rtr": False, "is_extended": False, "is_error": False, "is_fd": False,
                         "dlc": len(data), "data": base64.b64encode(data).decode()})


def write_mcap(path: Path, messages, metadata: dict | None = None, compression: str = "zstd",
               chunk_size: int = 16 * 1024) -> Path:
    """An MCAP file with ``messages`` (topic, log time, data bytes), written by the mcap library."""
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}[compression]
    with open(path, "wb") as fh:
        w = Writer(fh, compression=comp, chunk_size=chunk_size, index_types=IndexType.CHUNK | IndexType.METADATA)
        w.start(profile="", library="hostile")
        chans: dict[str, int] = {}
        for topic, _, _ in messages:
            if topic not in chans:
                chans[topic] = w.register_channel(topic, "json", w.register_schema(topic, "jsonschema", b"{}"))
        if metadata is not None:
            w.add_metadata("opener", metadata)
        for topic, t, data in messages:
            w.add_message(chans[topic], log_time=t, data=data, publish_time=t)
        w.finish()
    return path


def raw_messages(frames) -> list:
    return [(RAW, t, frame_json(t, fid, data)) for t, fid, data in frames]


@cache
def golden_head(n_ticks: int = 30) -> tuple:
    """The golden lock-step log's first ``n_ticks`` ticks: (t, id, data) frames and its metadata."""
    ack = CODEC["EM_Ack"].frame_id
    frames, acks = [], 0
    for t, fid, data, _ in mr.iter_frames(GOLDEN):
        frames.append((t, fid, data))
        acks += fid == ack
        if acks > n_ticks:
            break
    return tuple(frames), mr.read_metadata(GOLDEN)


def lockstep_log(path: Path, extra=(), compression: str = "zstd", chunk_size: int = 16 * 1024) -> Path:
    frames, meta = golden_head()
    msgs = raw_messages(frames)
    for i, m in extra:   # (index, message): hostile messages among the real ones
        msgs.insert(i, m)
    return write_mcap(path, msgs, meta, compression, chunk_size)


def analysis_frames(n: int = 600, ticks: bool = True, t0_ns: int = 1_000_000_000) -> list:
    """(t, id, data) of a run the track analysis accepts: 30 km/h, 300 V x 20 A, one switch."""
    dyn, bms, em = CODEC["VEH_Dynamics"], CODEC["BMS_Status"], CODEC["EM_Status"]
    out = []
    for k in range(n):
        t = t0_ns + k * 10_000_000
        if ticks:
            out.append((t, CODEC["SIM_Sync"].frame_id, sync_data(CODEC, k)))
        out.append((t, dyn.frame_id, dyn.encode({"vehicle_speed_kmh": 30.0}, k & 0xF)))
        out.append((t, bms.frame_id, bms.encode({"battery_voltage_v": 300.0, "battery_current_a": 20.0}, k & 0xF)))
        out.append((t, em.frame_id, em.encode({"u_f": 0.5 if k < n // 2 else 0.7, "ecu_mode": 1}, k & 0xF)))
    return out


def top_records(buf: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of each top-level record of a well-formed file."""
    out, pos = [], 8
    while pos + 9 <= len(buf) - 8:
        op, ln = struct.unpack_from("<BQ", buf, pos)
        out.append((pos, op, ln))
        pos += 9 + ln
        if op == 0x02:
            break
    return out


def chunks(buf: bytes) -> list[int]:
    return [off for off, op, _ in top_records(buf) if op == 0x06]


def zstd_rle(total: int, byte: bytes = b"\x00", content_size: int | None = None) -> bytes:
    """A zstd frame of RLE blocks: 4 bytes for every 128 KiB of output (a few KB -> GBs)."""
    hdr = struct.pack("<I", 0xFD2FB528)
    hdr += bytes([0x00, 0x38]) if content_size is None else bytes([0xC0, 0x38]) + struct.pack("<Q", content_size)
    bs = 1 << 17
    n, rest = divmod(total, bs)
    sizes = [bs] * n + ([rest] if rest else [])
    return hdr + b"".join(((i == len(sizes) - 1) | 2 | sz << 3).to_bytes(3, "little") + byte
                          for i, sz in enumerate(sizes))


def chunk_record(data: bytes, uncompressed_size: int, compression: bytes = b"zstd", crc: int = 0) -> bytes:
    body = struct.pack("<QQQI", 0, 0, uncompressed_size, crc) + struct.pack("<I", len(compression)) + compression
    body += struct.pack("<Q", len(data)) + data
    return struct.pack("<BQ", 0x06, len(body)) + body


def with_chunk_first(path: Path, record: bytes) -> Path:
    """A valid log with ``record`` put in front of its first chunk (the real data follows it)."""
    buf = lockstep_log(path).read_bytes()
    at = chunks(buf)[0]
    path.write_bytes(buf[:at] + record + buf[at:])
    return path


def read_all(path: Path) -> tuple[list, mr.ReadReport]:
    rep = mr.ReadReport()
    return list(mr.iter_frames(path, rep)), rep


def cli(*argv: str) -> tuple[int, str, str]:
    """``opener`` in this process (its own top-level handler): (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(argv))
        except SystemExit as exc:  # argparse's own refusals (an option's type) exit through SystemExit
            rc = exc.code
    return rc, out.getvalue(), err.getvalue()


def assert_one_line(rc: int, err: str, *fragments: str) -> None:
    assert rc != 0 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for f in fragments:
        assert f in lines[0], lines[0]


def peak_bytes(fn) -> tuple[object, int]:
    """fn() and the peak of Python and numpy allocations while it ran."""
    tracemalloc.start()
    try:
        res = fn()
        return res, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# -- the valid log still reads as before -------------------------------------------------------
def test_a_valid_log_reads_whole_and_replays_identical(tmp_path):
    frames, meta = golden_head()
    for comp in ("zstd", "lz4", ""):
        log = lockstep_log(tmp_path / f"ok{comp}.mcap", compression=comp, chunk_size=4096)
        got, rep = read_all(log)
        assert not rep.truncated and rep.rejected == 0
        assert [(t, fid, data) for t, fid, data, _ in got] == list(frames)
        assert mr.read_metadata(log) == meta
    cmp, info = replay_lockstep(log)
    assert cmp.ok and cmp.notes == [] and info["ticks_in_log"] >= 30


# -- decompression bombs and lying sizes ---------------------------------------------------------
def test_a_chunk_that_declares_a_huge_uncompressed_size_is_not_decompressed(tmp_path):
    buf = bytearray(lockstep_log(tmp_path / "a.mcap").read_bytes())
    second = chunks(bytes(buf))[1]
    struct.pack_into("<Q", buf, second + 9 + 16, 1 << 40)   # uncompressed_size of the second chunk
    f = tmp_path / "huge.mcap"
    f.write_bytes(bytes(buf))
    (got, rep), peak = peak_bytes(lambda: read_all(f))
    assert rep.truncated and "over the cap of" in rep.where and str(1 << 40) in rep.where
    assert 0 < len(got) < len(golden_head()[0])           # the first chunk's frames: what it holds
    assert peak < 64 << 20


def test_a_chunk_that_declares_less_than_it_holds_is_damage_not_a_big_buffer(tmp_path):
    buf = bytearray(lockstep_log(tmp_path / "a.mcap").read_bytes())
    first = chunks(bytes(buf))[0]
    struct.pack_into("<Q", buf, first + 9 + 16, 100)
    f = tmp_path / "small.mcap"
    f.write_bytes(bytes(buf))
    got, rep = read_all(f)
    assert got == [] and rep.truncated and "inflates to more than the 100 bytes it declares" in rep.where, rep.where


@pytest.mark.parametrize("content_size", [None, 3 << 30], ids=["unknown size", "frame declares 3 GiB"])
def test_a_zstd_bomb_of_a_few_kb_inflates_no_further_than_its_chunk_declares(tmp_path, content_size):
    bomb = zstd_rle(3 << 30, content_size=content_size)          # 98 KB -> 3 GiB of zeros
    assert len(bomb) < 100_000
    f = with_chunk_first(tmp_path / "bomb.mcap", chunk_record(bomb, 1 << 20))
    t = time.process_time()
    (got, rep), peak = peak_bytes(lambda: read_all(f))
    assert time.process_time() - t < 10
    assert got == [] and rep.truncated and "damaged data there" in rep.where, rep.where
    assert peak < 16 << 20


def test_a_chunk_of_zeros_is_damage_at_its_first_record(tmp_path):
    f = with_chunk_first(tmp_path / "zeros.mcap", chunk_record(zstd_rle(32 << 20), 32 << 20))
    t = time.process_time()
    got, rep = read_all(f)
    assert time.process_time() - t < 5       # not 3.7 million empty records parsed one by one
    assert got == [] and rep.truncated and "opcode 0" in rep.where


def test_an_honest_chunk_over_the_cap_is_refused_before_decompressing(tmp_path):
    f = with_chunk_first(tmp_path / "honest.mcap", chunk_record(zstd_rle(3 << 30), 3 << 30))
    (got, rep), peak = peak_bytes(lambda: read_all(f))
    assert got == [] and rep.truncated and f"over the cap of {mr.MAX_CHUNK_BYTES}" in rep.where
    assert peak < 16 << 20


def test_a_bomb_spread_over_many_chunks_stops_at_the_inflation_cap(tmp_path):
    # Each chunk holds 4 MiB of well-formed messages (on a topic nobody reads) and compresses to ~1 KB.
    cid = 7
    body = b"x" * 4000
    rec = struct.pack("<BQ", 0x05, 22 + len(body)) + struct.pack("<HIQQ", cid, 0, 0, 0) + body
    data = rec * ((4 << 20) // len(rec))
    import zstandard

    z = zstandard.compress(data)
    one = chunk_record(z, len(data))
    n = 40                                   # 160 MiB from a file of ~50 KB
    f = with_chunk_first(tmp_path / "spread.mcap", one * n)
    assert f.stat().st_size < 200_000
    _got, rep = read_all(f)
    assert rep.truncated and f"more than {mr.MAX_INFLATION}x the file's size" in rep.where
    assert rep.messages <= (mr.MAX_CHUNK_BYTES + mr.MAX_INFLATION * f.stat().st_size) // len(rec)


def test_an_lz4_chunk_is_bounded_too(tmp_path):
    import lz4.frame

    bomb = lz4.frame.compress(b"\x00" * (64 << 20))
    f = with_chunk_first(tmp_path / "lz4.mcap", chunk_record(bomb, 1 << 20, b"lz4"))
    (got, rep), peak = peak_bytes(lambda: read_all(f))
    assert got == [] and rep.truncated and "damaged data there" in rep.where
    assert peak < 24 << 20


def test_an_unknown_compression_or_a_bad_crc_is_named(tmp_path):
    f = with_chunk_first(tmp_path / "brotli.mcap", chunk_record(b"abc", 3, b"brotli"))
    assert "'brotli'" in read_all(f)[1].where
    buf = bytearray(lockstep_log(tmp_path / "a.mcap").read_bytes())
    struct.pack_into("<I", buf, chunks(bytes(buf))[0] + 9 + 24, 12345)   # its CRC
    f.write_bytes(bytes(buf))
    got, rep = read_all(f)
    assert got == [] and "CRC does not match" in rep.where


# -- huge or lying record lengths ------------------------------------------------------------------
@pytest.mark.parametrize("length", [2 ** 64 - 1, 2 ** 63, 2 ** 40, 10 ** 9])
def test_a_record_length_past_the_end_of_the_file_is_a_cut(tmp_path, length):
    buf = bytearray(lockstep_log(tmp_path / "a.mcap").read_bytes())
    at = chunks(bytes(buf))[1]
    struct.pack_into("<Q", buf, at + 1, length)
    f = tmp_path / "len.mcap"
    f.write_bytes(bytes(buf))
    (got, rep), peak = peak_bytes(lambda: read_all(f))
    assert rep.truncated and "the file ends there" in rep.where and got
    assert peak < 64 << 20


def test_a_chunk_record_over_the_record_cap_is_not_read(tmp_path):
    f = tmp_path / "sparse.mcap"
    good = lockstep_log(tmp_path / "a.mcap").read_bytes()
    at = chunks(good)[0]
    size = mr.MAX_RECORD_BYTES + (16 << 20)
    with open(f, "wb") as fh:    # a sparse file: the record's claimed bytes exist, and are never read
        fh.write(good[:at] + struct.pack("<BQ", 0x06, mr.MAX_RECORD_BYTES + 1))
        fh.truncate(size)
    (got, rep), peak = peak_bytes(lambda: read_all(f))
    assert got == [] and rep.truncated and f"over the cap of {mr.MAX_RECORD_BYTES}" in rep.where
    assert peak < 16 << 20


def test_records_inside_a_chunk_that_lie_about_their_length(tmp_path):
    frames, meta = golden_head()
    base = write_mcap(tmp_path / "none.mcap", raw_messages(frames), meta, compression="", chunk_size=1 << 20)
    buf = base.read_bytes()
    at = chunks(buf)[0]
    _, _, _usize, _, clen = struct.unpack_from("<QQQII", buf, at + 9)
    inner = at + 9 + 32 + clen + 8     # the first record inside the (uncompressed) chunk
    for length, why in ((2 ** 64 - 1, "runs past the end of its chunk"), (3, "message record cut short")):
        b = bytearray(buf)
        # find the first message record inside the chunk and give it this length
        off = inner
        while b[off] != 0x05:
            off += 9 + struct.unpack_from("<Q", b, off + 1)[0]
        struct.pack_into("<Q", b, off + 1, length)
        struct.pack_into("<I", b, at + 9 + 24, 0)    # no CRC: the damage itself must be found
        f = tmp_path / "inner.mcap"
        f.write_bytes(bytes(b))
        got, rep = read_all(f)
        assert got == [] and rep.truncated and why in rep.where, rep.where


def test_channel_topics_and_metadata_that_lie(tmp_path):
    frames, meta = golden_head()
    base = write_mcap(tmp_path / "top.mcap", raw_messages(frames[:50]), meta, compression="")
    buf = base.read_bytes()
    at = chunks(buf)[0]
    _, _, _, _, clen = struct.unpack_from("<QQQII", buf, at + 9)
    inner = at + 9 + 32 + clen + 8
    off = inner
    while buf[off] != 0x04:               # the channel record
        off += 9 + struct.unpack_from("<Q", buf, off + 1)[0]
    b = bytearray(buf)
    struct.pack_into("<I", b, off + 9 + 4, 2 ** 32 - 1)     # its topic's length
    struct.pack_into("<I", b, at + 9 + 24, 0)
    f = tmp_path / "topic.mcap"
    f.write_bytes(bytes(b))
    got, rep = read_all(f)
    assert got == [] and "topic runs past its record" in rep.where
    # metadata: a name or map length past its record -> no metadata (the readers go on without it)
    md = next(o for o, op, _ in top_records(buf) if op == 0x0C)
    for field_at in (md + 9, md + 9 + 4 + len("opener")):
        b = bytearray(buf)
        struct.pack_into("<I", b, field_at, 2 ** 32 - 1)
        f.write_bytes(bytes(b))
        assert mr.read_metadata(f) == {}
        assert len(read_all(f)[0]) == 50
    b = bytearray(buf)
    struct.pack_into("<Q", b, md + 1, 2 ** 63)
    f.write_bytes(bytes(b))
    assert mr.read_metadata(f) == {} and read_all(f)[1].truncated


def test_a_huge_metadata_record_is_skipped_not_read(tmp_path):
    f = write_mcap(tmp_path / "m.mcap", raw_messages(golden_head()[0][:10]), {"course": "x" * (2 << 20)})
    assert mr.read_metadata(f) == {}
    assert len(read_all(f)[0]) == 10


def test_a_fifo_a_device_or_a_directory_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    for p, why in ((fifo, "not a regular file"), (Path("/dev/zero"), "not a regular file"), (tmp_path, "cannot read log")):
        with pytest.raises(mr.LogError, match=why):
            read_all(p)
        assert mr.read_metadata(p) == {}
    rc, _, err = cli("replay", str(fifo))
    assert rc == 2
    assert_one_line(rc, err, "not a regular file")


# -- hostile /can/raw messages ----------------------------------------------------------------------
HOSTILE_FRAMES = {
    "not JSON": b"not json at all",
    "invalid UTF-8": b'{"id": 1, "data": "\xff\xfe"}',
    "a list": b"[1, 2, 3]",
    "a number": b"42",
    "no id": b'{"data": "AAAA"}',
    "id a list": b'{"id": [291], "data": "AAAA"}',
    "id a float": b'{"id": 291.5, "data": "AAAA"}',
    "id a string": b'{"id": "291", "data": "AAAA"}',
    "id a bool": b'{"id": true, "data": "AAAA"}',
    "id negative": b'{"id": -1, "data": "AAAA"}',
    "id over 29 bits": b'{"id": 536870912, "data": "AAAA"}',
    "id over 64 bits": b'{"id": 123456789012345678901234567890, "data": "AAAA"}',
    "no data": b'{"id": 291}',
    "data not base64": b'{"id": 291, "data": "!!!!"}',
    "data bad padding": b'{"id": 291, "data": "AAA"}',
    "data over 64 bytes": orjson.dumps({"id": 291, "data": base64.b64encode(bytes(65)).decode()}),
    "data a huge string": orjson.dumps({"id": 291, "data": "A" * 100_000}),
    "data an int": b'{"id": 291, "data": 1000000000000}',
    "data a list of 65": orjson.dumps({"id": 291, "data": [0] * 65}),
    "data a list with 256": b'{"id": 291, "data": [1, 256]}',
    "data a list of lists": b'{"id": 291, "data": [[1]]}',
    "data an object": b'{"id": 291, "data": {"1": 2}}',
    "dlc a string": b'{"id": 291, "data": "AAAA", "dlc": "x"}',
    "dlc over 64": b'{"id": 291, "data": "AAAA", "dlc": 65}',
    "deep nesting": b"[" * 5000 + b"]" * 5000,
    "a megabyte": b'{"id": 291, "data": "AAAA", "pad": "' + b"x" * (1 << 20) + b'"}',
    "empty": b"",
}


def test_every_kind_of_hostile_frame_is_skipped_and_counted_by_every_reader(tmp_path, capsys):
    frames, _ = golden_head()
    extra = [(5 + 3 * i, (RAW, frames[5 + i][0], m)) for i, m in enumerate(HOSTILE_FRAMES.values())]
    log = lockstep_log(tmp_path / "hostile.mcap", extra)
    got, rep = read_all(log)
    assert [(t, fid, data) for t, fid, data, _ in got] == list(frames)
    assert rep.rejected == len(HOSTILE_FRAMES) and not rep.truncated
    # replay: identical (the skipped messages were no frames), and it says what it skipped
    cmp, _ = replay_lockstep(log)
    assert cmp.ok and any(f"{len(HOSTILE_FRAMES)} messages on /can/raw skipped" in n for n in cmp.notes), cmp.notes
    rc, out, err = cli("replay", str(log))
    assert rc == 0 and "identical" in out and "skipped" in err and "Traceback" not in err
    # python-can's reader: the valid frames, a warning on stderr
    capsys.readouterr()
    msgs = list(McapReader(str(log)))
    assert [(m.arbitration_id, bytes(m.data)) for m in msgs] == [(fid, data) for _, fid, data in frames]
    assert "skipped" in capsys.readouterr().err


def test_the_analysis_reads_frames_through_the_shared_reader_with_the_same_numbers(tmp_path):
    frames = analysis_frames()
    clean = write_mcap(tmp_path / "clean.mcap", raw_messages(frames), {"strategy": "BM5", "course": "c"})
    msgs = raw_messages(frames)
    for i, m in enumerate(HOSTILE_FRAMES.values()):
        msgs.insert(10 + 4 * i, (RAW, frames[10 + i][0], m))
    dirty = write_mcap(tmp_path / "dirty.mcap", msgs, {"strategy": "BM5", "course": "c"})
    warnings: list[str] = []
    a, b = ta.read_run(clean, CODEC), ta.read_run(dirty, CODEC, warn=warnings.append)
    assert a.rejected_frames == 0 and b.rejected_frames == len(HOSTILE_FRAMES)
    for k in ("t", "v", "p", "x", "switch_t"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert any("skipped" in w for w in warnings)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 63, 2 ** 64 - 1) | st.floats(allow_nan=False) | st.text(max_size=30),
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c, max_size=5), max_leaves=20)
FRAME_FIELDS = st.dictionaries(
    st.sampled_from(["id", "data", "dlc", "is_fd", "is_extended", "header"]),
    JSON_VALUES | st.integers(0, mr.MAX_CAN_ID) | st.binary(max_size=80).map(lambda b: base64.b64encode(b).decode())
    | st.lists(st.integers(-5, 300), max_size=70) | st.integers(0, 70), max_size=6)


@settings(PROPS, max_examples=60)
@given(FRAME_FIELDS, JSON_VALUES, st.binary(max_size=200))
def test_parse_frame_on_anything_returns_a_valid_frame_or_says_why(obj, junk, raw):
    for data in (orjson.dumps(obj), orjson.dumps(junk), raw):
        got = mr.parse_frame(data)
        if isinstance(got, str):
            assert got and "\n" not in got
            continue
        fid, payload, d = got
        assert type(fid) is int and 0 <= fid <= mr.MAX_CAN_ID and len(payload) <= mr.MAX_CAN_DATA
        assert d.get("dlc") is None or 0 <= d["dlc"] <= mr.MAX_CAN_DATA


# -- values that would size arrays or sleeps ------------------------------------------------------------
def test_a_sync_tick_near_2_24_is_cut_not_a_gib_grid(tmp_path):
    frames = analysis_frames()
    k = len(frames) // 2                       # the sync of tick 300, its three frames after it
    frames[k] = (frames[k][0], CODEC["SIM_Sync"].frame_id, sync_data(CODEC, 2 ** 24 - 2))  # the largest tick (46 h)
    log = write_mcap(tmp_path / "tick.mcap", raw_messages(frames), {"strategy": "BM5", "course": "c"})
    warnings: list[str] = []
    run, peak = peak_bytes(lambda: ta.read_run(log, CODEC, warn=warnings.append))
    assert run.time_source == "sim" and run.t.size == 300 and peak < 64 << 20
    assert any("beyond a run's" in w for w in warnings), warnings
    assert run.missing_ticks == 0          # a corrupted tick is no ticks lost
    rc, out, err = cli("analyze", str(log), "--no-plots", "--json", "--out", str(tmp_path / "o"))
    assert rc == 0 and "Traceback" not in err and json.loads(out)[0]["runs"][0]["duration_s"] < 4


def test_a_log_time_jump_of_1e12_ns_is_cut_with_a_warning(tmp_path):
    frames = analysis_frames(ticks=False)
    frames = [(t + (10 ** 12 if i > len(frames) // 2 else 0), fid, d) for i, (t, fid, d) in enumerate(frames)]
    log = write_mcap(tmp_path / "jump.mcap", raw_messages(frames), {"strategy": "BM5", "course": "c"})
    warnings: list[str] = []
    run, peak = peak_bytes(lambda: ta.read_run(log, CODEC, warn=warnings.append))
    assert run.time_source == "log" and run.t.size < 400 and peak < 64 << 20
    assert any("log time jumps 1000 s" in w for w in warnings), warnings
    # the same jump, 10^17 ns (3 years): cut the same way, nothing sized by it
    frames2 = [(t + (10 ** 17 if i > len(frames) // 2 else 0), fid, d) for i, (t, fid, d) in enumerate(frames)]
    run = ta.read_run(write_mcap(tmp_path / "jump2.mcap", raw_messages(frames2)), CODEC, warn=warnings.append)
    assert run.t.size < 400


def test_a_speed_that_drives_too_far_or_is_not_a_number_is_one_line(tmp_path, monkeypatch):
    dyn = CODEC["VEH_Dynamics"]
    frames = analysis_frames(ticks=False)
    fast = [(t, fid, dyn.encode({"vehicle_speed_kmh": 650.0}) if fid == dyn.frame_id else d) for t, fid, d in frames]
    log = write_mcap(tmp_path / "fast.mcap", raw_messages(fast))
    run = ta.read_run(log, CODEC)                     # 6 s at 650 km/h: 1083 m, 108 000 points at 0.01 m
    monkeypatch.setattr(ta, "MAX_DISTANCE_POINTS", 100_000)   # (the real cap, 10^6, needs a 10 km log)
    with pytest.raises(ta.AnalysisError, match="more than 100000 points"):
        ta.analyse([run], step_m=0.01)
    monkeypatch.undo()
    nan = [(t, fid, dyn.encode({"vehicle_speed_kmh": float("nan")}) if fid == dyn.frame_id else d) for t, fid, d in frames]
    with pytest.raises(ta.AnalysisError, match="not a number"):
        ta.analyse([ta.read_run(write_mcap(tmp_path / "nan.mcap", raw_messages(nan)), CODEC)])


def test_time_that_does_not_advance_is_one_line(tmp_path):
    frames = [(5, fid, d) for _, fid, d in analysis_frames(ticks=False)]
    log = write_mcap(tmp_path / "still.mcap", raw_messages(frames))
    with pytest.raises(ta.AnalysisError, match="span no time"):
        ta.read_run(log, CODEC)


def test_a_realtime_replay_cuts_its_schedule_at_a_jump_and_does_not_sleep_for_it(tmp_path):
    frames, meta = golden_head()
    sync = CODEC["SIM_Sync"].frame_id
    # the 20th sync says tick 10^7 (28 h at 10 ms): the replay must not wait for it - a sync a minute
    # or more from the run's ticks is no tick of the run (ticks.split_ticks), skipped and counted
    k = [i for i, (_, fid, _) in enumerate(frames) if fid == sync][20]
    bad = list(frames)
    bad[k] = (bad[k][0], sync, sync_data(CODEC, 10 ** 7))
    log = write_mcap(tmp_path / "rt.mcap", raw_messages(bad), meta)
    import can

    bus = can.Bus(interface="virtual", channel=f"hostile-{os.getpid()}-{time.monotonic_ns()}")
    try:
        t = time.monotonic()
        cmp, _info = replay_realtime(log, bus, speed=20.0, collect_s=0.2)
        assert time.monotonic() - t < 10
    finally:
        bus.shutdown()
    # (unsigned, it is refused before its tick is even looked at: the live ECU took no tick from it either)
    assert cmp.left_out.get("sync_implausible", 0) + cmp.left_out.get("sync_forged", 0) == 1, (cmp.left_out, cmp.notes)


def test_a_realtime_replay_that_mismatches_exits_1(tmp_path):
    log = lockstep_log(tmp_path / "rt.mcap")
    import can

    ch = f"nobody-{time.monotonic_ns()}"
    with can.Bus(interface="virtual", channel=ch):  # a silent node of this process (alone there, the replay is refused)
        rc, out, err = cli("replay", str(log), "--realtime", "-i", "virtual", "-c", ch, "--speed", "50")
    assert "MISMATCH" in out and rc == 1, (rc, out, err)   # no ECU answered: nothing matched
    for bad in ("0", "-1", "nan", "1e-9", "1e9"):
        rc, _, err = cli("replay", str(log), "--realtime", "-i", "virtual", "-c", "x", "--speed", bad)
        assert rc == 2
        assert_one_line(rc, err, "--speed")


# -- names from the file never choose a path ----------------------------------------------------------
@pytest.mark.parametrize("course", ["../../etc/x", "/abs/path", "..", "a/../../b", "x\n\x1b[31mred", "c" * 500, ""])
def test_a_course_name_from_the_metadata_cannot_write_outside_out(tmp_path, course):
    (tmp_path / "logs").mkdir()
    log = write_mcap(tmp_path / "logs" / "run.mcap", raw_messages(analysis_frames(300)),
                     {"strategy": "BM5\n\x1b[2J", "course": course})
    out = tmp_path / "deep" / "out"
    rc, stdout, err = cli("analyze", str(log), "--no-plots", "--json", "--out", str(out))
    assert rc == 0, err
    res = json.loads(stdout)[0]
    assert "/" not in res["course"] and "\n" not in res["course"] and len(res["course"]) <= ta.MAX_NAME_CHARS
    assert res["runs"][0]["label"] == "BM5[2J"
    written = sorted(p for p in tmp_path.rglob("*") if p.is_file() and p.suffix != ".mcap")
    assert written and all(p.parent == out for p in written), written
    assert not Path("/abs").exists() and not (tmp_path / "etc").exists()


def test_the_output_guard_refuses_a_symlink_that_leads_outside(tmp_path):
    from vehicle_sim.bench.studies.track_report import output_path

    out = tmp_path / "out"
    out.mkdir()
    (out / "c_table.md").symlink_to(tmp_path / "elsewhere.md")
    with pytest.raises(ta.AnalysisError, match="outside"):
        output_path(out, "c", "_table.md")
    assert output_path(out, "../../etc/x", "_table.md").parent == out


# -- truncation, and any mutation of a valid log's structure ------------------------------------------
def test_a_log_cut_anywhere_gives_what_it_holds_and_ends(tmp_path):
    full = lockstep_log(tmp_path / "full.mcap", chunk_size=2048).read_bytes()
    n_full = len(read_all(tmp_path / "full.mcap")[0])
    f = tmp_path / "cut.mcap"
    last = -1
    for cut in list(range(0, 200, 7)) + list(range(200, len(full), max(1, len(full) // 60))) + [len(full) - 1]:
        f.write_bytes(full[:cut])
        try:
            got, rep = read_all(f)
        except mr.LogError as exc:
            assert cut < 8 and ("empty" in str(exc) or "not an MCAP" in str(exc))
            continue
        assert rep.truncated and len(got) >= last
        last = len(got)
    assert last <= n_full


HOSTILE_INTS = st.sampled_from([0, 1, 7, 8, 9, 21, 22, 23, 255, 2 ** 16 - 1, 2 ** 31, 2 ** 32 - 1, 2 ** 32,
                                2 ** 40, 2 ** 63, 2 ** 64 - 1]) | st.integers(0, 2 ** 64 - 1)


@cache
def base_logs() -> tuple[bytes, ...]:
    # The bytes are what the fuzzing needs: the files go with their directory (none left in /tmp).
    frames, meta = golden_head(12)
    msgs = raw_messages(frames) + [(ms.STATE_TOPIC, frames[-1][0], b'{"tick": 3, "ecu_mode": 1}')]
    with tempfile.TemporaryDirectory(prefix="hostile-base-") as tmp:
        d = Path(tmp)
        return tuple(write_mcap(d / f"b{c}.mcap", msgs, meta, compression=c, chunk_size=3000).read_bytes()
                     for c in ("zstd", ""))


@st.composite
def mutated_logs(draw) -> bytes:
    """A valid log with its structure attacked: a length, size or count field set to a hostile value,
    bytes overwritten, a record repeated or cut, somewhere a reader will meet it."""
    buf = bytearray(draw(st.sampled_from(base_logs())))
    recs = top_records(bytes(buf))
    for _ in range(draw(st.integers(1, 3))):
        if not recs:
            break
        off, op, ln = draw(st.sampled_from(recs))
        ln = min(ln, len(buf) - off - 9)     # a previous mutation may have made it lie
        kind = draw(st.sampled_from(["length", "u64 field", "u32 field", "overwrite", "repeat", "cut", "inner"]))
        if kind == "length":
            struct.pack_into("<Q", buf, off + 1, draw(HOSTILE_INTS))
        elif kind in ("u64 field", "u32 field") and ln >= 8:
            at = off + 9 + draw(st.integers(0, ln - 8))
            v = draw(HOSTILE_INTS)
            if kind == "u64 field":
                struct.pack_into("<Q", buf, at, v)
            else:
                struct.pack_into("<I", buf, at, v & 0xFFFFFFFF)
        elif kind == "overwrite":
            at = draw(st.integers(off, min(len(buf) - 1, off + 9 + ln)))
            junk = draw(st.binary(min_size=1, max_size=32))
            buf[at:at + len(junk)] = junk
        elif kind == "repeat":
            buf[off:off] = buf[off:off + 9 + ln]
        elif kind == "cut":
            del buf[draw(st.integers(off, min(len(buf), off + 9 + ln))):]
        elif kind == "inner" and op == 0x06 and ln > 40 and off + 9 + ln <= len(buf):
            # inside a chunk's records (the uncompressed base): a record length or a field in it
            at = off + 9 + draw(st.integers(28, ln - 8))
            struct.pack_into("<Q", buf, at, draw(HOSTILE_INTS))
            struct.pack_into("<I", buf, off + 9 + 24, 0)   # no CRC to catch it first
        recs = [r for r in top_records(bytes(buf)) if r[0] + 9 <= len(buf)]
    return bytes(buf)


def _every_reader(path: Path) -> None:
    """Each reader on ``path``: a result, or the project's error."""
    def attempt(fn):
        try:
            fn()
        except OpenerError as exc:
            assert "\n" not in str(exc)
    attempt(lambda: read_all(path))
    assert isinstance(mr.read_metadata(path), dict)
    attempt(lambda: split_ticks(path, mr.ReadReport()))
    attempt(lambda: list(McapReader(str(path))))
    attempt(lambda: replay_lockstep(path))
    attempt(lambda: ta.analyse([ta.read_run(path, CODEC)]))


@cache
def _calibration(ecu_path=None, map_path=None):
    from firmware_py.core.calibration import load_calibration

    return load_calibration(ecu_path, map_path)


@settings(PROPS, max_examples=60)
@given(mutated_logs())
def test_any_structural_mutation_gives_a_result_or_a_project_error(tmp_path_factory, data):
    from unittest import mock

    from vehicle_sim.bench.logs import replay

    f = tmp_path_factory.mktemp("mut") / "m.mcap"
    f.write_bytes(data)
    t = time.process_time()   # CPU, not wall: a second job beside this one is not the readers' cost
    # (the calibration, 0.5 s to load, is the same for every example)
    with contextlib.redirect_stderr(io.StringIO()), mock.patch.object(replay, "load_calibration", _calibration):
        _every_reader(f)
    assert time.process_time() - t < 20


@st.composite
def hostile_runs(draw) -> list:
    """A well-formed log of the four signals with hostile values where arrays and grids are sized
    from: sync ticks (any 32-bit value, HELLO, STOP), log times (any 64-bit value) and speeds."""
    n = draw(st.integers(3, 60))
    base = analysis_frames(n, ticks=False)
    out = []
    sync, dyn = CODEC["SIM_Sync"].frame_id, CODEC["VEH_Dynamics"]
    ticks = draw(st.lists(st.integers(0, 2 ** 32 - 1) | st.sampled_from([HELLO_TICK, 0, 1, 2]), min_size=n, max_size=n))
    times = draw(st.lists(st.integers(0, 2 ** 64 - 1) | st.integers(0, 10 ** 10), min_size=n, max_size=n))
    speeds = draw(st.lists(st.floats(0, 655.35) | st.just(float("nan")), min_size=n, max_size=n))
    for k in range(n):
        t = times[k] if draw(st.booleans()) else base[3 * k][0]
        out.append((t, sync, sync_data(CODEC, ticks[k], FLAG_STOP if draw(st.booleans()) and k > n - 3 else 0)))
        for _, fid, d in base[3 * k:3 * k + 3]:
            if fid == dyn.frame_id:
                d = dyn.encode({"vehicle_speed_kmh": speeds[k]}, k & 0xF)
            out.append((t, fid, d))
    return out


@PROPS
@given(hostile_runs(), st.sampled_from(["auto", "sim", "log"]))
def test_hostile_times_and_ticks_never_size_an_array_past_the_caps(tmp_path_factory, frames, time_source):
    f = write_mcap(tmp_path_factory.mktemp("run") / "r.mcap", raw_messages(frames))
    try:
        run = ta.read_run(f, CODEC, time_source=time_source)
    except OpenerError:
        return
    assert run.t.size <= MAX_RUN_S / ta.TD + 2
    try:
        a = ta.analyse([run, run])
    except OpenerError:
        return
    assert a.s.size <= ta.MAX_DISTANCE_POINTS


# -- the bombs under a memory cap, in fresh processes -------------------------------------------------------
CHILD = r"""
import contextlib, io, json, resource, sys
cap = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
from vehicle_sim.commands import main
for argv in json.loads(sys.argv[2]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    print(json.dumps({"argv": argv, "rc": rc, "out": out.getvalue(), "err": err.getvalue()}), flush=True)
"""


def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEM_CAP, MEM_CAP))


@pytest.fixture(scope="module")
def bombs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bombs")
    out = {"lying chunk": with_chunk_first(d / "lying.mcap", chunk_record(zstd_rle(1 << 30), 1 << 20)),
           "3 GiB frame": with_chunk_first(d / "frame.mcap", chunk_record(zstd_rle(3 << 30, content_size=3 << 30), 1 << 20)),
           "honest 3 GiB": with_chunk_first(d / "honest.mcap", chunk_record(zstd_rle(3 << 30), 3 << 30))}
    frames = analysis_frames(300)
    frames[600] = (frames[600][0], CODEC["SIM_Sync"].frame_id, sync_data(CODEC, 2 ** 24 - 2))  # the largest tick (46 h)
    out["tick 2^32-2"] = write_mcap(d / "tick.mcap", raw_messages(frames), {"strategy": "BM5", "course": "../../x"})
    jump = [(t + (10 ** 12 if i > 450 else 0), fid, dd) for i, (t, fid, dd) in enumerate(analysis_frames(300, ticks=False))]
    out["log-time jump"] = write_mcap(d / "jump.mcap", raw_messages(jump), {"course": "/abs/path"})
    out["hostile JSON"] = lockstep_log(d / "json.mcap", [(5 + i, (RAW, 1, m)) for i, m in enumerate(HOSTILE_FRAMES.values())])
    return out


def test_the_commands_on_the_bombs_under_a_1_5_gib_cap(bombs, tmp_path):
    cmds = []
    for name, f in bombs.items():
        cmds.append(["analyze", str(f), "--no-plots", "--json", "--time", "log" if "jump" in name else "auto",
                     "--out", str(tmp_path / "o")])
        cmds.append(["replay", str(f)])
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-c", CHILD, str(MEM_CAP), json.dumps(cmds)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=env)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-3000:]
    results = [json.loads(line) for line in p.stdout.splitlines()]
    assert len(results) == len(cmds)
    for r in results:
        assert "Traceback" not in r["err"] and "MemoryError" not in r["err"], r
        if r["rc"] != 0:   # a one-line error, or (replay) a summary that says MISMATCH or INCOMPLETE LOG
            assert r["rc"] in (1, 2)
            errors = [ln for ln in r["err"].splitlines() if ": error: " in ln]
            verdict = "result: MISMATCH" in r["out"] or "result: INCOMPLETE LOG" in r["out"]
            assert len(errors) == 1 or (r["rc"] == 1 and verdict and not errors), r
    by = {(r["argv"][0], r["argv"][1]): r for r in results}
    assert by[("analyze", str(bombs["tick 2^32-2"]))]["rc"] == 0
    assert by[("replay", str(bombs["hostile JSON"]))]["rc"] == 0
    assert all(p.parent == tmp_path / "o" for p in tmp_path.rglob("*") if p.is_file())


def test_the_cli_and_python_can_player_on_a_bomb_in_a_capped_process(bombs, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "analyze", str(bombs["lying chunk"]), "--no-plots",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env,
                       preexec_fn=_limit)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "opener analyze: error: " in lines[0] and "missing signals" in lines[0], lines
    p = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c", f"bomb-{os.getpid()}",
                        "--ignore-timestamps", str(bombs["lying chunk"])],
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=env, preexec_fn=_limit)
    assert p.returncode == 0 and "Traceback" not in p.stderr and "truncated" in p.stderr, p.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    p = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c", "x", str(junk)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=env, preexec_fn=_limit)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "not an MCAP file" in p.stderr, p.stderr
