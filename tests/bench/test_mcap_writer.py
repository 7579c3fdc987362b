"""The recorder's own way of adding messages to an MCAP file (mcap_fast.message_adder) writes
the file the mcap library's ``Writer.add_message`` writes, byte for byte, and the log's
readers read it."""

from __future__ import annotations

import io
import random

from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from vehicle_sim.bench.logs.mcap_fast import message_adder
from vehicle_sim.bench.logs.mcap_schema import raw_json, raw_record


def _file(fast: bool, messages, chunk_size: int) -> bytes:
    out = io.BytesIO()
    w = Writer(out, compression=CompressionType.ZSTD, chunk_size=chunk_size, index_types=IndexType.ALL)
    w.start(profile="", library="test")
    sid = w.register_schema("s", "jsonschema", b"{}")
    chans = [w.register_channel(f"/t{i}", "json", sid, {}) for i in range(3)]
    add = message_adder(w)
    for ch, t, pub, seq, data in messages:
        if fast:
            add(chans[ch], t, data, pub, seq)
        else:
            w.add_message(chans[ch], log_time=t, data=data, publish_time=pub, sequence=seq)
    w.finish()
    return out.getvalue()


def test_the_recorders_message_records_are_the_mcap_writers_byte_for_byte():
    rng = random.Random(17)
    # Times that go back now and then (a retried tick, states that come late), several chunks.
    messages = [(rng.randrange(3), 10_000 + i * 10 - rng.randrange(50), 5_000 + i, i % 70_000,
                 bytes(rng.randrange(256) for _ in range(rng.randrange(0, 90)))) for i in range(3000)]
    for chunk_size in (4096, 4 << 20):
        fast, slow = _file(True, messages, chunk_size), _file(False, messages, chunk_size)
        assert fast == slow
    got = [(m.log_time, m.publish_time, m.sequence, m.data)
           for _, _, m in make_reader(io.BytesIO(_file(True, messages, 4096))).iter_messages(log_time_order=False)]
    assert got == [(t, pub, seq, data) for _, t, pub, seq, data in messages]


def test_a_writer_without_chunks_gets_the_library_path():
    out = io.BytesIO()
    w = Writer(out, use_chunking=False)
    w.start()
    ch = w.register_channel("/t", "json", w.register_schema("s", "jsonschema", b"{}"), {})
    message_adder(w)(ch, 5, b"{}", 5, 1)
    w.finish()
    assert [m.data for _, _, m in make_reader(io.BytesIO(out.getvalue())).iter_messages()] == [b"{}"]


def test_the_raw_frame_record_is_the_dumped_dict_for_every_kind_of_frame():
    rng = random.Random(3)
    for _ in range(3000):
        bus = rng.choice(["can0", "239.74.163.2", 'odd "name" \\ é', ""])
        fid = rng.choice([0x10, 0x7FF, rng.randrange(1 << 29)])
        t = rng.choice([0, 1, 999_999_999, rng.randrange(1 << 63), -rng.randrange(1 << 40)])
        flags = [rng.random() < 0.3 for _ in range(4)]
        data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 8, 64])))
        assert raw_record(bus, t, fid, data, *flags) == raw_json(bus, t, fid, data, *flags)
    # Not bools (a caller's 0/1): the plain path, the same bytes as before.
    assert raw_record("can0", 5, 1, b"", 0, 1, 0, 0) == raw_json("can0", 5, 1, b"", 0, 1, 0, 0)
