"""Frames a babbler got past E2E, and what the ECU made of them.

On the ECU's E2E-only input ids (VEH_Dynamics, the inverters', the BMS's, the clutch's) a random
payload passes the CRC-8 once in 256, and the alive counter cannot tell a forger from the sender:
E2E guards against faults, not against a node that sends. In lock-step the ECU judges a tick's
frames of one id together (firmware_py.can_io.InputAssembler): a forged frame beside the genuine
one is a conflict, one outside the message's schedule is refused, so a forged frame moves an input
only in a tick whose genuine frame was lost (a node's full receive queue). SecOC's ids (pedals,
brake, the lock-step's) take none at all.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dbc.codec import default_codec
from vehicle_sim.bench.logs.mcap_reader import iter_frames


def forged_e2e_inputs(log: Path, report: dict[str, Any]) -> int:
    """Frames in ``log`` on the plant's E2E-only (not authenticated) ids that pass their E2E check,
    beyond the number the plant sent on each (``report``: the run's ``--json``)."""
    sent = report["plant_tx_by_id"]
    e2e_only = {m.frame_id: m for m in default_codec().messages
                if m.protected and not m.secured and hex(m.frame_id) in sent}
    passing: dict[int, int] = {}
    for _, fid, data, _ in iter_frames(log):
        if fid in e2e_only and e2e_only[fid].check(data) is None:
            passing[fid] = passing.get(fid, 0) + 1
    return sum(max(0, n - sent.get(hex(fid), 0)) for fid, n in passing.items())


# The reasons an E2E-only frame that passes its CRC is refused for: a tick holding two different
# acceptable ones, a tick the message is not due in, a counter the receiver does not accept.
PAST_CRC_REFUSALS = ("conflict", "off_schedule", "counter_repeat", "counter_jump")


def refused_past_crc(report: dict[str, Any]) -> int:
    """Frames the ECU refused though they passed their CRC (``report``: the run's ``--json``)."""
    return sum(n for per in (report.get("ecu_rejected") or {}).values()
               for why, n in per.items() if why in PAST_CRC_REFUSALS)
