"""The export's MF4 writer (records built in blocks) writes what python-can's MF4Writer (a record a
frame) writes: both files read back with python-can's MF4 reader (asammdf) frame for frame equal,
for every kind of frame, on several buses, across more than one block."""

from __future__ import annotations

import random

import can
import pytest

pytest.importorskip("asammdf")

from vehicle_sim.bench.logs import writers  # noqa: E402


def _frames(n: int) -> list[can.Message]:
    rng = random.Random(5)
    t0 = 1_798_000_000.25
    out = []
    for i in range(n):
        kind = rng.randrange(10)
        data = bytes(rng.randrange(256) for _ in range(rng.choice((0, 3, 8, 12, 64))))
        out.append(can.Message(
            timestamp=t0 + i * 0.001, arbitration_id=rng.randrange(0x800) if kind < 6 else rng.randrange(1 << 29),
            is_extended_id=kind >= 6, data=b"" if kind == 9 else data, dlc=4 if kind == 9 else None,
            is_fd=len(data) > 8 and kind not in (8, 9), is_error_frame=kind == 8, is_remote_frame=kind == 9,
            bitrate_switch=kind == 7, channel=1 + i % 2, check=False))
    return out


def _read(path) -> list[tuple]:
    return [(round(m.timestamp, 6), m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc, m.is_fd,
             m.is_error_frame, m.is_remote_frame, m.bitrate_switch, m.channel) for m in can.LogReader(str(path))]


def test_the_block_writer_reads_back_as_python_cans_own(tmp_path, monkeypatch):
    frames = _frames(2500)
    mf4 = writers.mf4_module()
    monkeypatch.setattr(writers.mf4_writer(), "BLOCK", 1000)   # three blocks of data frames, and the rest
    ours = writers.mf4_writer()(str(tmp_path / "ours.mf4"), frames[0].timestamp)
    theirs = mf4.MF4Writer(str(tmp_path / "theirs.mf4"))
    for m in frames:
        ours.on_message_received(m)
        theirs.on_message_received(m)
    ours.stop()
    theirs.stop()
    a, b = _read(tmp_path / "ours.mf4"), _read(tmp_path / "theirs.mf4")
    assert len(a) == len(frames) and sorted(a) == sorted(b)
    assert {k for *_, k in a} == {1, 2}
