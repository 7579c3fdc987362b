#!/usr/bin/env python3
"""Bus load of the communication matrix at 500 kbit/s, from the DBC, with worst-case bit stuffing.

    python scripts/bus_load.py [--dbc dbc/opener.dbc] [--bitrate 500000] [--limit 35] [--daq-dtos N [--daq-prescaler P]]
        [--fd [--data-bitrate 2000000] [--daq-dto-bytes B]]

Classical CAN, 11-bit ids: a frame of n data bytes has 47 + 8n bits (start,
arbitration, control, CRC, ACK, EOF, 3 bits interframe space); worst-case
stuffing adds one bit per 4 in the 34 + 8n stuffed bits, floor((34 + 8n - 1) / 4).
Event-triggered lock-step frames count at their nominal 10 ms; XCP's frames, on demand, count only
as --daq-dtos: the DTOs (8-byte frames on XCP_Res) an XCP DAQ list sends per 10 ms step, every
--daq-prescaler-th step (docs/xcp.md: an ODT holds 7 bytes on classical CAN, so each FLOAT32 or ULONG
signal is a DTO of its own; 1-byte signals can share one; the ECU's DAQ budget is 5 % of the bus, so ten
such signals need --daq-prescaler 6).

--fd: a CAN FD bus. The matrix's frames stay classical (the nodes send and read classic frames
only); the DTOs are FD frames of --daq-dto-bytes bytes (PID, time stamp, signals; padded to the least
FD length), their data phase at --data-bitrate (bit-rate switch), the rest at --bitrate; the
ECU's FD DAQ budget is 0.9 % of the bus (the whole under 30 %, the default --limit on FD). Ten
4-byte signals and a 4-byte time stamp are one 45-byte DTO (a 48-byte frame): --daq-dtos 1
--daq-dto-bytes 45 --daq-prescaler 4. Exits 1 above --limit %.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dbc.common.cli import OneLineParser

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbc import load_database  # noqa: E402
from firmware_py.xcp.protocol import DAQ_MAX_BUS_SHARE, DAQ_MAX_BUS_SHARE_FD, DATA_BITRATE_FD, dto_frame_length, fd_frame_bits


def frame_bits(n: int, extended: bool = False) -> int:
    if extended:
        return 67 + 8 * n + (54 + 8 * n - 1) // 4
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dbc", type=Path, default=None)
    ap.add_argument("--bitrate", type=int, default=500_000)
    ap.add_argument("--limit", type=float, default=None, help="percent (default 35, on --fd 30)")
    ap.add_argument("--daq-dtos", type=int, default=0, metavar="N", help="XCP DTOs per 10 ms step (a DAQ list)")
    ap.add_argument("--daq-prescaler", type=int, default=1, metavar="P", help="the DAQ list's prescaler")
    ap.add_argument("--fd", action="store_true", help="CAN FD: the DTOs are FD frames")
    ap.add_argument("--data-bitrate", type=int, default=DATA_BITRATE_FD, metavar="N", help="CAN FD's data phase, bit/s")
    ap.add_argument("--daq-dto-bytes", type=int, default=8, metavar="B", help="bytes of each DTO (on --fd; 1-64)")
    a = ap.parse_args()
    if a.bitrate <= 0 or a.data_bitrate <= 0 or not 1 <= a.daq_dto_bytes <= 64 or a.daq_prescaler < 1 or a.daq_dtos < 0:
        ap.error("--bitrate and --data-bitrate above 0, --daq-dto-bytes 1 to 64, --daq-prescaler at least 1, "
                 "--daq-dtos not negative")
    if a.limit is None:
        a.limit = 30.0 if a.fd else 35.0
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
        n = dto_frame_length(a.daq_dto_bytes, True) if a.fd else 8
        bits = fd_frame_bits(n, a.bitrate, a.data_bitrate) if a.fd else frame_bits(8)
        rate = 100.0 * a.daq_dtos / a.daq_prescaler
        load = bits * rate / a.bitrate * 100
        total += load
        print(f"{'XCP DAQ':16s} 0x7f1 {n:4d} {10 * a.daq_prescaler:9d} {bits:5.0f} {rate:9.1f} {load:7.2f}"
              f"   ({a.daq_dtos} {'FD ' if a.fd else ''}DTOs every {a.daq_prescaler} steps"
              + (f", data phase at {a.data_bitrate / 1e6:g} Mbit/s" if a.fd else "") + ")")
        budget = 100 * (DAQ_MAX_BUS_SHARE_FD if a.fd else DAQ_MAX_BUS_SHARE)
        if load > budget + 1e-9:   # firmware_py/xcp/slave.py's DAQ budget
            print(f"(the ECU refuses this DAQ list at START: {load:.2f} % is above its DAQ budget of {budget:g} % of the bus)")
    print(f"total bus load at {a.bitrate / 1000:.0f} kbit/s{' (CAN FD)' if a.fd else ''}, worst-case stuffing: "
          f"{total:.1f} % (limit {a.limit:g} %)")
    return 0 if total <= a.limit else 1


if __name__ == "__main__":
    sys.exit(main())
