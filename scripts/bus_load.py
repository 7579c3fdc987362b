#!/usr/bin/env python3
"""Bus load of the communication matrix at 500 kbit/s, from the DBC, with worst-case bit stuffing.

    python scripts/bus_load.py [--dbc dbc/opener.dbc] [--bitrate 500000] [--limit 35] [--daq-dtos N [--daq-prescaler P]]

Classical CAN, 11-bit ids: a frame of n data bytes has 47 + 8n bits (start,
arbitration, control, CRC, ACK, EOF, 3 bits interframe space); worst-case
stuffing adds one bit per 4 in the 34 + 8n stuffed bits, floor((34 + 8n - 1) / 4).
Event-triggered lock-step frames count at their nominal 10 ms; XCP's frames, on demand, count only
as --daq-dtos: the DTOs (8-byte frames on XCP_Res) an XCP DAQ list sends per 10 ms step, every
--daq-prescaler-th step (docs/xcp.md: an ODT holds 7 bytes on classical CAN, so each FLOAT32 or ULONG
signal is a DTO of its own; 1-byte signals can share one). Exits 1 above --limit %.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from firmware_py.shell import OneLineParser

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbc import load_database  # noqa: E402


def frame_bits(n: int, extended: bool = False) -> int:
    if extended:
        return 67 + 8 * n + (54 + 8 * n - 1) // 4
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dbc", type=Path, default=None)
    ap.add_argument("--bitrate", type=int, default=500_000)
    ap.add_argument("--limit", type=float, default=35.0, help="percent")
    ap.add_argument("--daq-dtos", type=int, default=0, metavar="N", help="XCP DTOs per 10 ms step (a DAQ list)")
    ap.add_argument("--daq-prescaler", type=int, default=1, metavar="P", help="the DAQ list's prescaler")
    a = ap.parse_args()
    db = load_database(a.dbc)
    total = 0.0
    print(f"{'message':16s} {'id':>6s} {'DLC':>4s} {'cycle ms':>9s} {'bits':>5s} {'frames/s':>9s} {'load %':>7s}")
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        if not m.cycle_time:
            print(f"{m.name:16s} 0x{m.frame_id:03x} {m.length:4d} {'-':>9s}   (no cycle time: not counted)")
            continue
        bits = frame_bits(m.length, m.is_extended_frame)
        rate = 1000.0 / m.cycle_time
        load = bits * rate / a.bitrate * 100
        total += load
        print(f"{m.name:16s} 0x{m.frame_id:03x} {m.length:4d} {m.cycle_time:9d} {bits:5d} {rate:9.1f} {load:7.2f}")
    if a.daq_dtos > 0:
        bits, rate = frame_bits(8), 100.0 * a.daq_dtos / max(1, a.daq_prescaler)
        load = bits * rate / a.bitrate * 100
        total += load
        print(f"{'XCP DAQ':16s} 0x7f1 {8:4d} {10 * max(1, a.daq_prescaler):9d} {bits:5d} {rate:9.1f} {load:7.2f}"
              f"   ({a.daq_dtos} DTOs a step)")
    print(f"total bus load at {a.bitrate / 1000:.0f} kbit/s, worst-case stuffing: {total:.1f} % (limit {a.limit:g} %)")
    return 0 if total <= a.limit else 1


if __name__ == "__main__":
    sys.exit(main())
