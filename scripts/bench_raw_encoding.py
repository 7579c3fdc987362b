#!/usr/bin/env python3
"""How to encode /can/raw's tick messages: JSON (a JSON schema) or protobuf (a FileDescriptorSet), measured.

    python scripts/bench_raw_encoding.py [LOG] [--repeats 3]

Takes the frames of a lock-step log (default the golden 30 s NEDC log), groups them by log time
into one message a tick as the recorder does, and measures for each encoding, on the same frames:
writing (frames -> message bytes), reading (message bytes -> (receive time, id, data, flags) per
frame, what ``iter_frames`` yields) and the zstd-compressed size of all messages (4 MiB chunks, as
the recorder writes). Medians of ``--repeats``, per frame.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import statistics
import sys
import time
from itertools import groupby
from pathlib import Path

import orjson
import zstandard

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vehicle_sim.bench.logs.mcap_reader import iter_frames  # noqa: E402


def _proto():
    """A CanFrames message class built from a FileDescriptorProto (what the file would carry as its schema)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fdp = descriptor_pb2.FileDescriptorProto(name="opener_can.proto", package="opener", syntax="proto3")
    f = fdp.message_type.add(name="CanFrame")
    T = descriptor_pb2.FieldDescriptorProto
    for i, (name, typ) in enumerate([("t", T.TYPE_FIXED64), ("id", T.TYPE_UINT32), ("data", T.TYPE_BYTES),
                                     ("extended", T.TYPE_BOOL), ("fd", T.TYPE_BOOL), ("error", T.TYPE_BOOL),
                                     ("remote", T.TYPE_BOOL)], 1):
        f.field.add(name=name, number=i, type=typ, label=T.LABEL_OPTIONAL)
    m = fdp.message_type.add(name="CanFrames")
    m.field.add(name="bus", number=1, type=T.TYPE_STRING, label=T.LABEL_OPTIONAL)
    m.field.add(name="tick_ns", number=2, type=T.TYPE_FIXED64, label=T.LABEL_OPTIONAL)
    m.field.add(name="frames", number=3, type=T.TYPE_MESSAGE, label=T.LABEL_REPEATED, type_name=".opener.CanFrame")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("opener.CanFrames"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", nargs="?", type=Path, default=ROOT / "tests" / "golden" / "nedc_30s_bm13_lockstep.mcap")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    pubs = [t for t, *_ in iter_frames(a.log, publish_time=True)]
    frames = [(t, pub, fid, data) for (t, fid, data, _), pub in zip(iter_frames(a.log), pubs)]
    ticks = [(t, [(pub, fid, data) for _, pub, fid, data in g]) for t, g in groupby(frames, key=lambda f: f[0])]
    n = len(frames)
    Frames = _proto()

    def json_write() -> list[bytes]:
        out = []
        for t, fs in ticks:
            out.append(orjson.dumps({"header": {"stamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "can0"},
                                     "frames": [{"t": p, "id": i, "data": base64.b64encode(d).decode()} for p, i, d in fs]}))
        return out

    def json_read(msgs: list[bytes]) -> int:
        k = 0
        a2b = binascii.a2b_base64
        for m in msgs:
            for f in orjson.loads(m)["frames"]:
                _ = (f["t"], f["id"], a2b(f["data"], strict_mode=True), f.get("is_extended"), f.get("is_fd"))
                k += 1
        return k

    def proto_write() -> list[bytes]:
        out = []
        for t, fs in ticks:
            m = Frames(bus="can0", tick_ns=t)
            for p, i, d in fs:
                m.frames.add(t=p, id=i, data=d)
            out.append(m.SerializeToString())
        return out

    def proto_read(msgs: list[bytes]) -> int:
        k = 0
        for b in msgs:
            m = Frames.FromString(b)
            for f in m.frames:
                _ = (f.t, f.id, f.data, f.extended, f.fd)
                k += 1
        return k

    def size(msgs: list[bytes]) -> int:
        c = zstandard.ZstdCompressor()
        total, buf = 0, []
        held = 0
        for m in msgs:
            buf.append(m)
            held += len(m) + 31   # + an MCAP message record's header
            if held > 4 << 20:
                total += len(c.compress(b"".join(buf)))
                buf, held = [], 0
        return total + (len(c.compress(b"".join(buf))) if buf else 0)

    def timed(fn, *args) -> float:
        runs = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            fn(*args)
            runs.append(time.perf_counter() - t0)
        return statistics.median(runs)

    print(f"{a.log.name}: {n} frames in {len(ticks)} tick messages ({n / len(ticks):.1f} a message); "
          f"medians of {a.repeats}, per frame")
    for name, write, read in (("JSON", json_write, json_read), ("protobuf", proto_write, proto_read)):
        msgs = write()
        assert read(msgs) == n
        w, r = timed(write), timed(read, msgs)
        print(f"  {name:9s} write {w / n * 1e6:5.2f} us, read {r / n * 1e6:5.2f} us, "
              f"{sum(map(len, msgs)) / n:5.1f} bytes raw, {size(msgs) / n:5.2f} bytes zstd")
    return 0


if __name__ == "__main__":
    sys.exit(main())
