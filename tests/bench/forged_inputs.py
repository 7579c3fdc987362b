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
from unittest import mock

from dbc.codec import COUNTER_SIGNAL, CRC_SIGNAL, default_codec
from dbc.common.units import TICK_S
from firmware_py.can_io import InputAssembler
from vehicle_sim.bench.logs import replay
from vehicle_sim.bench.logs.mcap_reader import iter_frames
from vehicle_sim.bench.logs.ticks import split_ticks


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


def inputs_off_the_calm_run(flood_log: Path, calm_log: Path, tolerance: float = 0.01) -> list[str]:
    """The frames the flood run's ECU took on its E2E-only input ids whose values are off the calm
    run's frame of the same id and tick by more than ``tolerance`` of a signal's range: forged values
    taken. The calm run is the same drive without the flood (lock-step: the same ticks); what the ECU
    took is what replay's ECU takes from the flood log - the same, where the test has the replay
    identical. The tolerance leaves the drive room to differ a little (a tick whose input was held
    in a conflict); a random payload lands within 1 % of every signal of its message rarely."""
    codec = default_codec()
    e2e_only = {m.frame_id: m for m in codec.messages if m.protected and not m.secured}
    calm: dict[tuple[int, int], dict[str, float]] = {}
    for tf in split_ticks(calm_log):
        for fid, data in tf.inputs:
            m = e2e_only.get(fid)
            if m is not None and m.check(data) is None:
                calm[(tf.tick, fid)] = m.decode(data)
    taken: list[tuple[int, int, bytes]] = []

    class Recording(InputAssembler):
        def update(self, frame_id: int, data: bytes, now: float = 0.0) -> bool:
            ok = super().update(frame_id, data, now)
            if ok and frame_id in e2e_only:
                taken.append((round(now / TICK_S), frame_id, data))
            return ok

    with mock.patch.object(replay, "InputAssembler", Recording):
        replay.replay_lockstep(flood_log)
    off = []
    for tick, fid, data in taken:
        m = e2e_only[fid]
        want = calm.get((tick, fid))
        if want is None:
            off.append(f"tick {tick}: {m.name} {data.hex()} (the calm run has none)")
            continue
        got = m.decode(data)
        for sig in m.signals:
            if sig.name in (CRC_SIGNAL, COUNTER_SIGNAL):
                continue
            span = (sig.raw_max - sig.raw_min) * abs(sig.scale)
            if abs(got[sig.name] - want[sig.name]) > tolerance * span:
                off.append(f"tick {tick}: {m.name}.{sig.name} {got[sig.name]:g} (calm {want[sig.name]:g})")
    return off
