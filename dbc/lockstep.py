"""The rig's own control frames, SIM_Sync and EM_Ack, in one place.

Both are authenticated (dbc.secoc): a retried tick is a new frame with the
same tick and the next freshness value, and a node verifies each before it
uses it, so no other node on the bus can pace the lock-step, or end a run
with a forged STOP. With a DBC that only E2E-protects them (a CRC, the tick's
low four bits as alive counter), the receivers check length and CRC.

The schedule (``period_ticks``): in lock-step the plant sends each of its
messages at the ticks k with k mod n = 0, n its DBC cycle time in ticks, and
at no other; the ECU refuses an unauthenticated input outside it
(firmware_py.can_io.InputAssembler).
"""

from __future__ import annotations

from dbc.common.units import TICKS_PER_S

HELLO_TICK = 0xFFFFFF     # SIM_Sync(HELLO): a new run starts; the EM resets and acknowledges
FLAG_STOP = 1             # the last tick of the run
FLAG_RETRY = 2            # the plant repeats a tick whose acknowledgement did not come


def period_ticks(cycle_time_ms: int | None) -> int:
    """A message's period in lock-step ticks: its DBC cycle time (none: every tick)."""
    return max(1, round((cycle_time_ms or 10) * TICKS_PER_S / 1000))


def sync_data(codec, tick: int, flags: int = 0, secoc=None) -> bytes:
    """A SIM_Sync frame; signed by ``secoc`` (the plant's dbc.secoc.SecOC) where the DBC authenticates it."""
    m = codec["SIM_Sync"]
    data = m.encode({"tick": tick, "sync_flags": flags}, tick & 0xF)
    return secoc.sign(m, data) if m.secured and secoc is not None else data


def ack_data(codec, tick: int, ecu_mode: int, secoc=None) -> bytes:
    m = codec["EM_Ack"]
    data = m.encode({"tick": tick, "ecu_mode": ecu_mode}, tick & 0xF)
    return secoc.sign(m, data) if m.secured and secoc is not None else data


def read_sync(codec, data: bytes) -> tuple[int, int] | None:
    """(tick, flags) of a SIM_Sync frame, or None if it does not check (length, CRC). An
    authenticated one is only decoded here: a node verifies it first (dbc.secoc)."""
    m = codec["SIM_Sync"]
    if m.check(data) is not None:
        return None
    d = m.decode(data)
    return int(d["tick"]), int(d["sync_flags"])


def read_ack(codec, data: bytes) -> tuple[int, int] | None:
    """(tick, ecu_mode) of an EM_Ack frame, or None if it does not check."""
    m = codec["EM_Ack"]
    if m.check(data) is not None:
        return None
    d = m.decode(data)
    return int(d["tick"]), int(d["ecu_mode"])
