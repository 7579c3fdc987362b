"""The rig's virtual bus delivers a frame to every bus on the channel, even while one leaves.

python-can's own ``VirtualBus.send`` walks the channel's list of queues while ``shutdown``
takes one out; the receiver after the leaver then misses the frame. The test makes the
leaving happen at the worst moment - a receiver that shuts its bus down as the frame reaches
it, as an in-process XCP master does when it has its answer - so it fails on python-can's
send every time, not once in 200 000 frames."""

from __future__ import annotations

import itertools

import can
import pytest

from dbc.bus.opening import open_bus

_CHANNELS = itertools.count()


def _leaves_on_first_frame(bus: can.BusABC) -> None:
    put = bus.queue.put  # type: ignore[attr-defined]

    def put_then_leave(item, block: bool = True, timeout: float | None = None) -> None:
        put(item, block, timeout)
        bus.shutdown()

    bus.queue.put = put_then_leave  # type: ignore[attr-defined]


def _deliveries(sender: can.BusABC, channel: str) -> tuple[int, int]:
    """(frames the recorder got, frames the receiver after the leaver got) for one frame sent
    while the bus before them leaves as it is delivered to."""
    leaver = can.Bus(interface="virtual", channel=channel)
    after = can.Bus(interface="virtual", channel=channel)
    recorder = open_bus({"interface": "virtual", "channel": channel}, recorder=True)
    _leaves_on_first_frame(leaver)
    try:
        sender.send(can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False))
        got = [sum(1 for _ in iter(lambda b=b: b.recv(0.0), None)) for b in (recorder, after)]
        return got[0], got[1]
    finally:
        for b in (after, recorder, sender):
            b.shutdown()


def test_a_bus_leaving_mid_send_costs_no_other_receiver_the_frame():
    channel = f"leave-{next(_CHANNELS)}"
    sender = open_bus({"interface": "virtual", "channel": channel})
    assert _deliveries(sender, channel) == (1, 1)


def test_python_cans_own_virtual_send_loses_it_there():
    """The set-up above does reach the defect: python-can's own send, same moment, loses the
    frame for the receiver after the leaver (a skip, not a failure, the day python-can's own
    send no longer does: then the rig's work-round in dbc.bus.opening can go)."""
    channel = f"leave-{next(_CHANNELS)}"
    sender = can.Bus(interface="virtual", channel=channel)
    got = _deliveries(sender, channel)
    if got == (1, 1):
        pytest.skip(f"python-can {can.__version__}'s VirtualBus.send no longer loses a frame when a bus leaves")
    assert got == (1, 0)
