"""Frame I/O on an open bus: the frame type the rig sends, and a send and a receive that never raise.

A node must never block its 10 ms step on a bus that does not drain, nor end on a
link that went down: ``send_with_retry`` backs off a few times on a full transmit
queue and then gives the frame up (counted); ``recv_or_none`` reads a receive error
as nothing received (counted), and the loop goes on.
"""

from __future__ import annotations

import copy
import errno
import time

import can
import can.cli


class Frame(can.Message):
    """A python-can ``Message`` that is cheap to copy: python-can's virtual bus deep-copies
    every frame once for every other bus on its channel (``VirtualBus.send``), and
    ``Message.__deepcopy__`` (a new Message built through ``__init__``, its bytearray through
    ``copy.deepcopy``) was a third of the embedded rig's tick. Same fields, same behaviour."""

    __slots__ = ()

    def __deepcopy__(self, memo):
        new = _new_frame(Frame)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        ch = self.channel
        new.channel = ch if ch is None or type(ch) in (str, int) else copy.deepcopy(ch, memo)
        new.dlc = self.dlc
        new.data = bytearray(self.data)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new


_new_frame = object.__new__


def frame(arbitration_id: int, data: bytes) -> Frame:
    """A classic 11-bit data frame to send (``Frame``)."""
    return Frame(arbitration_id=arbitration_id, data=data, is_extended_id=False)


class SendStats:
    """What a node's send path went through: retries after a full transmit queue, frames given up."""

    __slots__ = ("congested_until", "dropped", "errors", "retries")

    def __init__(self) -> None:
        self.retries = 0
        self.dropped = 0
        self.errors: dict[str, int] = {}
        self.congested_until = 0.0


BACKOFF_S = (0.0002, 0.0005, 0.001, 0.002)  # up to ~3.7 ms: a queue that drains does so by then
CONGESTED_S = 0.01   # after a frame was given up: one try per frame, no waiting, for one step
LINK_DOWN = {errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.ENETUNREACH}


def send_with_retry(bus, msg, stats: SendStats) -> bool:
    """Send one frame. On a full transmit queue (python-can raises CanOperationError,
    ENOBUFS on SocketCAN) back off and retry a few times, then give the frame up and
    count it; a queue still full after that makes the next step's frames go with one
    try each, so a node never blocks its 10 ms step on a bus that does not drain. A
    link that is down (ENETDOWN, ENODEV) is not retried at all. Never raises."""
    tries = 1 if time.monotonic() < stats.congested_until else len(BACKOFF_S) + 1
    for attempt in range(tries):
        try:
            bus.send(msg)
            return True
        except (can.CanError, OSError) as exc:
            code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
            key = type(exc).__name__ + (f"({code})" if code else "")
            stats.errors[key] = stats.errors.get(key, 0) + 1
            if code in LINK_DOWN or attempt == tries - 1:
                break
            stats.retries += 1
            time.sleep(BACKOFF_S[attempt])
    if tries > 1:
        stats.congested_until = time.monotonic() + CONGESTED_S
    stats.dropped += 1
    return False


def recv_or_none(bus, timeout: float | None, errors: dict[str, int] | None = None):
    """``bus.recv(timeout)``, but a receive error (the link went down: SocketCAN reports
    ENETDOWN once on every socket) is counted in ``errors`` and reads as nothing
    received, after waiting out ``timeout`` - the caller's loop goes on, and frames
    flow again when the link is back."""
    try:
        return bus.recv(timeout)
    except (can.CanError, OSError) as exc:
        if errors is not None:
            code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
            key = type(exc).__name__ + (f"({code})" if code else "")
            errors[key] = errors.get(key, 0) + 1
        if timeout:
            time.sleep(min(timeout, 0.05))
        return None
