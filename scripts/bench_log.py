#!/usr/bin/env python3
"""What the log format costs: size of the message indexes, and whether the recorder keeps up.

    python scripts/bench_log.py [--cycle ftp75] [--duration S] [--log FILE]

1. Drives the cycle (default the full FTP-75, 2474 s) in lock-step with recording
   (``opener run``: two processes over udp_multicast in a private network namespace
   where this script may make one - it re-executes itself under ``unshare -n`` as root
   - else the embedded default) and prints the frames sent and recorded: the
   recorder keeps up when none is missed.
2. The cost of the message indexes in that file, exactly, from its summary: every
   chunk index records the length of the message index records after its chunk
   (``message_index_length``) and one 10-byte offset per channel for them; the file
   without them is what the rig wrote before (chunk and metadata indexes only). With
   ``--rewrite`` it also rewrites the log's own messages chunk for chunk with the
   ``mcap`` library both ways (the same chunk boundaries, zstd, the same records;
   attachments left out) and prints both sizes - a check of the first figure, slow
   on a long log (minutes for a full FTP-75).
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

from mcap.reader import make_reader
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


def index_cost(path: Path) -> tuple[int, int, int]:
    """(bytes of message indexes, messages, chunks) of a finished log, from its summary."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or summary.statistics is None:
        raise SystemExit(f"bench_log: {path} has no summary (a recorder killed before its end?)")
    chunks = summary.chunk_indexes
    cost = sum(c.message_index_length + 10 * len(c.message_index_offsets) for c in chunks)
    return cost, summary.statistics.message_count, len(chunks)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycle", default="ftp75")
    ap.add_argument("--duration", type=float, help="s of the cycle (default: all of it)")
    ap.add_argument("--log", type=Path, help="measure this log instead of driving a new one")
    ap.add_argument("--rewrite", action="store_true", help="also rewrite the log both ways (slow on a long log)")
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
            log = Path(os.environ.get("BENCH_LOG_KEEP", tmp / "run.mcap"))
            cmd = [sys.executable, "-m", "vehicle_sim.commands", "run", "--cycle", a.cycle, "--strategy", "BM13",
                   *(["--duration", str(a.duration)] if a.duration else []), *bus, "--log", str(log), "--json"]
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
            if p.returncode != 0:
                raise SystemExit(f"bench_log: opener run failed: {p.stderr.strip().splitlines()[-1:]}")
            r = json.loads(p.stdout)
            sent = r["plant_tx_frames"] + r["ecu_tx_frames"]
            print(f"1. {a.cycle} {r['duration_s']:.0f} s in lock-step, {r['topology']} on {r['bus']}: "
                  f"{r['wall_s']:.0f} s wall ({r['duration_s'] / r['wall_s']:.1f}x real time); frames sent {sent}, "
                  f"recorded {r['recorded_frames']}, missed {r.get('recorder_missed_frames', 0)}", flush=True)
        if not log.is_file():
            raise SystemExit(f"bench_log: {log}: no such log")
        size = log.stat().st_size
        cost, messages, chunks = index_cost(log)
        print(f"2. {log.name}: {size} bytes, {messages} messages in {chunks} chunks; message indexes {cost} bytes "
              f"({cost / messages:.1f} a message): without them {size - cost} bytes, so +{cost / (size - cost) * 100:.0f} %",
              flush=True)
        if a.rewrite:
            full, att = rewrite(log, IndexType.ALL)
            old, _ = rewrite(log, IndexType.CHUNK | IndexType.METADATA)
            print(f"   rewritten chunk for chunk without its {att} bytes of attachments: every index {full} bytes, "
                  f"chunk and metadata indexes only {old} bytes: message indexes {full - old} bytes, "
                  f"+{(full - old) / old * 100:.0f} %")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
