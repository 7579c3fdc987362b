"""The rig's own control frames, SIM_Sync and EM_Ack, in one place.

Both carry a CRC like every other protected frame, with the tick's low four
bits as their alive counter: a retried tick is the same frame again (so the
receivers check only length and CRC, and use the tick itself as sequence).
Without the CRC a single foreign frame on id 0x10 with bit 0 of byte 4 set
would end a real-time run.
"""

from __future__ import annotations

HELLO_TICK = 0xFFFFFFFF   # SIM_Sync(HELLO): a new run starts; the EM resets and acknowledges
FLAG_STOP = 1             # the last tick of the run
FLAG_RETRY = 2            # the plant repeats a tick whose acknowledgement did not come


def sync_data(codec, tick: int, flags: int = 0) -> bytes:
    return codec["SIM_Sync"].encode({"tick": tick, "sync_flags": flags}, tick & 0xF)


def ack_data(codec, tick: int, ecu_mode: int) -> bytes:
    return codec["EM_Ack"].encode({"tick": tick, "ecu_mode": ecu_mode}, tick & 0xF)


def read_sync(codec, data: bytes) -> tuple[int, int] | None:
    """(tick, flags) of a SIM_Sync frame, or None if it does not check (length, CRC)."""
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
