"""/can/raw as one message a tick (log format 2): the same frames as one message a frame (format 1),
read the same by every reader, and as hostile-input-safe.

The recorder is fed the same frames twice, once for each layout, with the same start epoch: what
the readers see must be the same frame for frame (id, data, flags, log and receive times), the
decoded channels the same message for message."""

from __future__ import annotations

import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import can
import orjson
import pytest
from mcap.writer import CompressionType, IndexType, Writer

from dbc.codec import default_codec
from dbc.lockstep import sync_data
from vehicle_sim.bench.logs import mcap_reader as mr
from vehicle_sim.bench.logs import mcap_schema as ms
from vehicle_sim.bench.logs import mcap_writer as mw
from vehicle_sim.bench.logs.mcap_can import McapReader
from vehicle_sim.bench.logs.replay import replay_lockstep
from vehicle_sim.bench.logs.ticks import split_ticks
from vehicle_sim.commands import main

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap"
CODEC = default_codec()
SYNC = CODEC["SIM_Sync"].frame_id


def _golden_frames(n: int = 6000) -> list[tuple]:
    """(log time, receive time, id, data) of the golden (format 1) log's first ``n`` frames."""
    pubs = [t for t, *_ in mr.iter_frames(GOLDEN, publish_time=True)][:n]
    return [(t, pub, fid, data) for (t, fid, data, _), pub in zip(mr.iter_frames(GOLDEN), pubs)]


def _record(path: Path, layout: str, frames, tick_time: bool = True) -> Path:
    t0 = frames[0][0]
    log = mw.McapLog(path, CODEC, tick_time=tick_time, raw_layout=layout, t0_ns=t0)
    for i, (_, pub, fid, data) in enumerate(frames):
        log.frame(pub, fid, data)
        if i == 100:   # one frame of every kind the matrix has none of, between the plant's frames
            log.frame(pub + 1, 0x18DAF110, b"\x01\x02", is_extended=True)
            log.frame(pub + 2, 0x7E0, bytes(range(12)), is_fd=True)
            log.frame(pub + 3, 0x0, b"", is_error=True)
            log.frame(pub + 4, 0x123, b"", is_remote=True)
    log.close()
    assert log.failed is None
    return path


def _flags(d: dict) -> tuple:
    return tuple(bool(d.get(k)) for k in ("is_extended", "is_fd", "is_error", "is_rtr"))


def _both(tmp_path: Path, tick_time: bool = True) -> tuple[Path, Path]:
    frames = _golden_frames()
    return (_record(tmp_path / "f1.mcap", "frame", frames, tick_time),
            _record(tmp_path / "f2.mcap", "tick", frames, tick_time))


@pytest.mark.parametrize("tick_time", [True, False])
def test_both_layouts_of_the_same_frames_read_the_same(tmp_path, tick_time):
    old, new = _both(tmp_path, tick_time)
    assert mr.read_metadata(new)["log_format"] == ms.LOG_FORMAT and "log_format" not in mr.read_metadata(old)
    for publish in (False, True):
        a = [(t, fid, data, _flags(d), d["header"]["frame_id"]) for t, fid, data, d in mr.iter_frames(old, publish_time=publish)]
        b = [(t, fid, data, _flags(d), d["header"]["frame_id"]) for t, fid, data, d in mr.iter_frames(new, publish_time=publish)]
        assert len(a) == 6004 and a == b
    # the decoded channels: message for message, log and publish times included
    for publish in (False, True):
        a = [m for m in mr.iter_messages(old, publish_time=publish) if m[0] != ms.RAW_TOPIC]
        b = [m for m in mr.iter_messages(new, publish_time=publish) if m[0] != ms.RAW_TOPIC]
        assert len(a) > 5000 and a == b
    # /can/raw: a message a tick (about 11 frames) in lock-step, a 10 ms window in real time
    rep_a, rep_b = mr.ReadReport(), mr.ReadReport()
    list(mr.iter_messages(old, report=rep_a))
    list(mr.iter_messages(new, report=rep_b))
    assert rep_a.topics[ms.RAW_TOPIC] == 6004 and rep_b.topics[ms.RAW_TOPIC] * 5 < 6004


def test_a_lock_step_log_of_ticks_splits_and_replays_as_the_frame_log_does(tmp_path):
    old, new = _both(tmp_path)
    a, b = split_ticks(old), split_ticks(new)
    assert len(a) > 400 and [(k.tick, k.inputs, k.ecu, k.t_ns, k.acked) for k in a] == [
        (k.tick, k.inputs, k.ecu, k.t_ns, k.acked) for k in b]
    (ca, _), (cb, _) = replay_lockstep(old), replay_lockstep(new)
    assert cb.ok and (ca.compared, ca.identical) == (cb.compared, cb.identical)


def test_python_can_reads_one_message_a_frame_and_logconvert_writes_them(tmp_path):
    old, new = _both(tmp_path)
    a = [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_fd, m.is_error_frame,
          m.is_remote_frame) for m in can.LogReader(str(old))]
    b = [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_fd, m.is_error_frame,
          m.is_remote_frame) for m in McapReader(str(new))]
    assert len(a) == 6004 and a == b
    p = subprocess.run([sys.executable, "-m", "can.logconvert", str(new), str(tmp_path / "out.asc")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert len(list(can.LogReader(str(tmp_path / "out.asc")))) == 6004


# -- hostile logs of format 2 ------------------------------------------------------------------
def _log(path: Path, payloads: list[bytes]) -> Path:
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, index_types=IndexType.CHUNK | IndexType.METADATA)
        w.start(profile="", library="hostile")
        c = w.register_channel(ms.RAW_TOPIC, "json", w.register_schema(ms.FRAMES_SCHEMA_NAME, "jsonschema", b"{}"))
        w.add_metadata("opener", {"log_format": "2", "mode": "lockstep"})
        for i, data in enumerate(payloads):
            w.add_message(c, log_time=i * 10_000_000, publish_time=i * 10_000_000, sequence=i, data=data)
        w.finish()
    return path


def _tick(t: int, frames) -> bytes:
    return ms.frames_json(b'"can0"', t, True, [(t + i, fid, data, False, False, False, False)
                                                for i, (fid, data) in enumerate(frames)])


def _cli(*argv: str) -> tuple[int, str]:
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, err.getvalue()


def test_a_message_that_claims_a_million_frames_is_skipped_in_bounded_memory(tmp_path):
    good = _tick(0, [(SYNC, sync_data(CODEC, 0))])
    log = _log(tmp_path / "m.mcap", [good, b'{"tick_time":true,"frames":[' + b",".join([b"{}"] * 1_000_000) + b"]}",
                                     b'{"tick_time":true,"frames":[' + b",".join([b'{"id":16}'] * 5000) + b"]}", good])
    rep = mr.ReadReport()
    tracemalloc.start()
    t0 = time.process_time()   # CPU, not wall: a second job beside this one is not the reader's cost
    got = list(mr.iter_frames(log, rep))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert [fid for _, fid, _, _ in got] == [SYNC, SYNC]
    assert rep.rejected == 2 and "over the cap" in rep.rejected_first
    assert peak < 16 << 20 and time.process_time() - t0 < 5


def test_hostile_frames_inside_a_tick_are_skipped_one_by_one(tmp_path):
    bad = [1, "x", None, [], {"id": -1, "t": 0, "data": ""}, {"id": 16, "t": -1, "data": ""},
           {"id": 16, "t": 0, "data": "!!"}, {"id": 16, "t": 0, "data": "A" * 100_000},
           {"id": 16, "t": 0, "data": "AA==", "dlc": 99}, {"id": 2 ** 63, "t": 0, "data": ""},
           {"id": 16, "t": 0.5, "data": ""}]
    msg = orjson.loads(_tick(0, [(SYNC, sync_data(CODEC, 0)), (0x100, bytes(8))]))
    msg["frames"][1:1] = bad
    log = _log(tmp_path / "h.mcap", [orjson.dumps(msg), b'{"frames":{"id":16}}', b'{"frames":[],"tick_time":"x"}'])
    rep = mr.ReadReport()
    got = list(mr.iter_frames(log, rep))
    assert [(fid, data) for _, fid, data, _ in got] == [(SYNC, sync_data(CODEC, 0)), (0x100, bytes(8))]
    assert rep.rejected == len(bad) + 2


def test_ticks_out_of_order_and_a_flood_without_syncs_are_one_line(tmp_path):
    backwards = _log(tmp_path / "b.mcap", [_tick(10_000_000 * (5 - k), [(SYNC, sync_data(CODEC, 5 - k)), (0x100, bytes(8))])
                                           for k in range(5)])
    assert len(list(mr.iter_frames(backwards))) == 10
    flood = _log(tmp_path / "f.mcap", [_tick(0, [(0x5A5, bytes([i & 0xFF] * 8)) for i in range(1024)])
                                       for _ in range(100)])
    t0 = time.process_time()
    assert sum(1 for _ in mr.iter_frames(flood)) == 102_400
    for log in (backwards, flood):
        rc, err = _cli("replay", str(log), "--no-progress")
        assert rc != 0 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert time.process_time() - t0 < 20
