#!/usr/bin/env python3
"""One run, both log formats: are the readers' frames, the decoded channels and the exports the same?

    python scripts/log_same_run.py OLD.mcap [--exports DIR] [--out DIR]

OLD is a log of format 1 (/can/raw one message a frame), recorded by ``opener run``. Its frames
are fed, in its file order and with their receive times, to McapLog in format 2 (one message a
tick) with OLD's start epoch: "the same run" is then the same frames on the same bus at the same
times, which a second recording of a lock-step drive is not quite (wall-clock receive times and
SecOC's session nonces differ). Compared:

1. every frame as ``iter_frames`` yields it from both (log time, receive time, id, data, flags);
2. every message of every decoded channel (/can/<Message>): topic, log time, publish time, bytes;
3. with ``--exports DIR`` (OLD's exports by an earlier ``opener export``, named OLD's stem + .asc,
   .blf, ...): the export of the format-2 log to each format, read back with python-can
   (``can.LogReader``), against DIR's file, frame for frame (time, id, data, flags, channel); OLD's stem + ``_recv.asc``: exported with ``--time receive``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from vehicle_sim.bench.logs.mcap_reader import iter_frames, iter_messages, read_metadata  # noqa: E402
from vehicle_sim.bench.logs.mcap_schema import RAW_TOPIC  # noqa: E402
from vehicle_sim.bench.logs.mcap_writer import McapLog  # noqa: E402

EXPORTS = (".asc", ".blf", ".log", ".trc", ".csv", ".mf4")
FLAGS = ("is_extended", "is_fd", "is_error", "is_rtr")


def rewrite(old: Path, new: Path) -> int:
    """OLD's frames recorded again in format 2 at ``new``; the frames written."""
    meta = read_metadata(old)
    pubs = [t for t, *_ in iter_frames(old, publish_time=True)]
    frames = [(t, fid, data, d) for t, fid, data, d in iter_frames(old)]
    log = McapLog(new, tick_time=meta.get("mode") == "lockstep", raw_layout="tick", t0_ns=frames[0][0],
                  bus_name=frames[0][3]["header"]["frame_id"], overwrite=True)
    for (_, fid, data, d), pub in zip(frames, pubs):
        log.frame(pub, fid, data, *(bool(d.get(k)) for k in FLAGS))
    log.close()
    if log.failed:
        raise SystemExit(f"log_same_run: {log.failed}")
    return log.frames


def frames_of(log: Path) -> list[tuple]:
    pubs = [t for t, *_ in iter_frames(log, publish_time=True)]
    return [(t, pub, fid, data, tuple(bool(d.get(k)) for k in FLAGS), d["header"].get("frame_id"))
            for (t, fid, data, d), pub in zip(iter_frames(log), pubs)]


def decoded_of(log: Path) -> list[tuple]:
    def decoded(topic: str) -> bool:
        return topic.startswith("/can/") and topic != RAW_TOPIC

    pubs = [t for topic, t, _ in iter_messages(log, publish_time=True) if decoded(topic)]
    return [(topic, t, pub, bytes(data)) for (topic, t, data), pub in
            zip(((m for m in iter_messages(log) if decoded(m[0]))), pubs)]


def read_back(path: Path) -> list[tuple]:
    return [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_fd, m.is_error_frame,
             m.is_remote_frame, m.dlc, m.channel) for m in can.LogReader(str(path))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("old", type=Path)
    ap.add_argument("--exports", type=Path, help="OLD's exports, named OLD's stem + suffix")
    ap.add_argument("--out", type=Path, help="where the format-2 log and its exports go (default a temporary folder)")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="opener-same-run-"))
    out.mkdir(parents=True, exist_ok=True)
    new = out / (a.old.stem + "_format2.mcap")
    n = rewrite(a.old, new)
    print(f"{a.old.name}: {n} frames recorded again in format 2 ({new.stat().st_size} bytes, was "
          f"{a.old.stat().st_size})")
    bad = 0
    fa, fb = frames_of(a.old), frames_of(new)
    same = fa == fb
    bad += not same
    print(f"  frames (log time, receive time, id, data, flags, bus): {len(fa)} and {len(fb)}, "
          f"{'identical' if same else 'DIFFERENT'}")
    da, db = decoded_of(a.old), decoded_of(new)
    same = da == db
    bad += not same
    print(f"  decoded channels (topic, log time, publish time, bytes): {len(da)} and {len(db)} messages, "
          f"{'identical' if same else 'DIFFERENT'}")
    if a.exports:
        for ext in (*EXPORTS, "_recv.asc"):   # _recv: exported with --time receive
            ref = a.exports / (a.old.stem + ext)
            if not ref.is_file():
                print(f"  {ext}: no {ref}")
                continue
            mine = out / (new.stem + ext)
            base = ["--time", "receive"] if ext.startswith("_recv") else []
            p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "export", str(new), str(mine), *base,
                                "--overwrite", "--no-progress"], capture_output=True, text=True, cwd=ROOT)
            if p.returncode != 0:
                print(f"  {ext}: export failed: {p.stderr.strip()}")
                bad += 1
                continue
            ra, rb = read_back(ref), read_back(mine)
            same = ra == rb
            bad += not same
            print(f"  export {ext}: {len(ra)} and {len(rb)} frames read back, {'identical' if same else 'DIFFERENT'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
