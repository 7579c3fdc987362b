#!/usr/bin/env python3
"""What the log format costs: size of the message indexes, and whether the recorder keeps up.

    python scripts/bench_log.py [--cycle ftp75] [--duration S] [--log FILE]

1. Drives the cycle (default the full FTP-75, 2474 s) in lock-step with recording
   (``opener run``: two processes over udp_multicast in a private network namespace
   where this script may make one - it re-executes itself under ``unshare -n`` as root
   - else the embedded default) and prints the frames sent and recorded: the
   recorder keeps up when none is missed.
2. Rewrites the log's own messages twice with the ``mcap`` library, chunk for chunk
   (the same chunk boundaries, zstd, the same records), once with every index (what
   the rig writes now) and once with chunk and metadata indexes only (what it wrote
   before message indexes), and prints both sizes and the difference: the cost of
   the message indexes, measured on the same messages. The rewrite with every index
   must come out within a few bytes of the rig's own file (it shows the rewrite is
   faithful; attachments are not copied, so they are subtracted).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

ROOT = Path(__file__).resolve().parents[1]
UDP_GROUP = "239.74.163.3"


def rewrite(path: Path, index_types: IndexType) -> tuple[int, int]:
    """(size of the rewritten file, bytes of attachments left out), chunk boundaries kept."""
    out = io.BytesIO()
    w = Writer(out, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024, index_types=index_types)
    w.start(profile="", library="opener")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    attachments = 0

    def take(rec) -> None:
        if isinstance(rec, Schema):
            schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                                                     dict(rec.metadata))
        elif isinstance(rec, Message):
            w.add_message(channel_ids[rec.channel_id], log_time=rec.log_time, publish_time=rec.publish_time,
                          sequence=rec.sequence, data=rec.data)

    with open(path, "rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True, skip_magic=False).records:
            if isinstance(rec, Chunk):
                for inner in breakup_chunk(rec):
                    take(inner)
                w.flush()  # this chunk ends where the rig's did
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                attachments += len(rec.data)
            else:
                take(rec)
    w.finish()
    return len(out.getvalue()), attachments


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycle", default="ftp75")
    ap.add_argument("--duration", type=float, help="s of the cycle (default: all of it)")
    ap.add_argument("--log", type=Path, help="measure this log instead of driving a new one")
    ap.add_argument("--in-netns", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="opener-bench-log-"))
    try:
        log = a.log
        if log is None:
            if not a.in_netns and os.geteuid() == 0 and shutil.which("unshare"):
                setup = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
                argv = " ".join([sys.executable, __file__, "--in-netns", *sys.argv[1:]])
                return subprocess.call(["unshare", "-n", "sh", "-c", f"{setup} && {argv}"])
            bus = ["-i", "udp_multicast", "-c", UDP_GROUP] if a.in_netns else ["--embedded"]
            log = tmp / "run.mcap"
            cmd = [sys.executable, "-m", "vehicle_sim.commands", "run", "--cycle", a.cycle, "--strategy", "BM13",
                   *(["--duration", str(a.duration)] if a.duration else []), *bus, "--log", str(log), "--json"]
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
            if p.returncode != 0:
                raise SystemExit(f"bench_log: opener run failed: {p.stderr.strip().splitlines()[-1:]}")
            r = json.loads(p.stdout)
            sent = r["plant_tx_frames"] + r["ecu_tx_frames"]
            print(f"1. {a.cycle} {r['duration_s']:.0f} s in lock-step, {r['topology']} on {r['bus']}: "
                  f"{r['wall_s']:.0f} s wall ({r['duration_s'] / r['wall_s']:.1f}x real time); frames sent {sent}, "
                  f"recorded {r['recorded_frames']}, missed {r.get('recorder_missed_frames', 0)}")
        size = log.stat().st_size
        full, att = rewrite(log, IndexType.ALL)
        old, _ = rewrite(log, IndexType.CHUNK | IndexType.METADATA)
        print(f"2. {log.name}: {size} bytes ({att} of them attachments); rewritten chunk for chunk without "
              f"attachments: every index {full} bytes (the rig's file less its attachments: {size - att}), "
              f"chunk and metadata indexes only {old} bytes")
        print(f"   message indexes cost {full - old} bytes, +{(full - old) / old * 100:.0f} % on the file without them")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
