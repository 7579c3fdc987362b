"""Opening a bus: python-can's ``can.Bus`` for a resolved configuration, made to fit the rig.

Opening a bus that is not there is one line saying how to make it, never a traceback.
A node's bus gets its acceptance filters (dbc.bus.filters); a recorder's gets a receive
buffer past the kernel's default cap where it may; the frames the kernel dropped at a
full receive queue can be read back (``rx_queue_drops``) for the run's report. A virtual
bus delivers every frame to every bus on its channel even while another one leaves it.
"""

from __future__ import annotations

import errno
import queue
import socket
import sys
import time
from collections.abc import Iterable
from copy import deepcopy
from pathlib import Path
from typing import Any

import can
import can.cli
from can.interfaces.virtual import VirtualBus

from dbc.bus.filters import node_filters
from dbc.bus.options import DEFAULT, BusError, _one_line

SETUP_HINT = "create it with: sudo scripts/setup_vcan.sh (or name another bus with -i/-c)"


def interface_exists(name: str) -> bool:
    return Path("/sys/class/net", name).exists()


def socketcan_available() -> bool:
    try:
        s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


def open_bus(cfg: dict[str, Any], receive_own_messages: bool = False, rcvbuf: int = 4 << 20, recorder: bool = False,
             consumes: Iterable[int] | None = None):
    """python-can bus for ``cfg`` (every key a keyword of can.Bus, as create_bus_from_namespace
    passes them); BusError with a one-line reason when it cannot be opened.

    ``consumes``: the ids this node reads (the DBC's receive list of the node): the bus gets them
    as acceptance filters (``node_filters``: combined with a user's ``--filter``), applied where
    the interface offers it - SocketCAN in the kernel, other interfaces in their driver or in
    python-can - so a frame on any other id never reaches the node's code. None (the recorder,
    tools): the user's filters only, everything else heard.

    ``recorder``: a listener that must lose nothing gets its receive buffer past
    net.core.rmem_max where it may. The nodes do not: under a flood a deep queue
    only hands a real-time ECU stale frames late (a 2000 frames/s flood then
    degraded it), where a shallow one drops the excess."""
    cfg = dict(cfg)
    interface = cfg.pop("interface")
    channel = cfg.pop("channel")
    if consumes is not None:
        cfg["can_filters"] = node_filters(consumes, cfg.get("can_filters"))
    # The rig's own: a node that heard its own frames would take them for another's.
    cfg["receive_own_messages"] = receive_own_messages
    if interface == "virtual" and cfg.get("fd") and "protocol" not in cfg:
        # The virtual bus carries FD frames either way; --fd makes it say so (bus.protocol).
        cfg["protocol"] = can.CanProtocol.CAN_FD
    if interface == "socketcan":
        if not socketcan_available():
            raise BusError(f"this kernel has no SocketCAN support (AF_CAN unavailable): cannot use {channel}; "
                           "on such a machine run inside scripts/vcan_vm.sh, or use -i virtual")
        if not interface_exists(str(channel)):
            raise BusError(f"no CAN interface '{channel}' on this machine: {SETUP_HINT}")
    try:
        bus = can.Bus(interface=interface, channel=channel, **cfg)
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        reason = _one_line(exc)
        if isinstance(exc, OSError) and exc.errno == errno.ENODEV:
            reason = f"no such device '{channel}': {SETUP_HINT}"
        raise BusError(f"cannot open {interface}:{channel}: {reason}") from None
    sock = _socket_of(bus)
    if sock is not None and rcvbuf:
        bus.rcvbuf_bytes = _enlarge_rcvbuf(sock, rcvbuf, force=recorder)  # type: ignore[attr-defined]  # ours, read by reports
    if cfg.get("can_filters") and not getattr(bus, "_is_filtered", False):
        _drain_past_filtered(bus)
    if isinstance(bus, VirtualBus) and hasattr(bus, "channel") and hasattr(bus, "queue"):
        _send_to_every_receiver(bus)
    return bus


def _send_to_every_receiver(bus: VirtualBus) -> None:
    """python-can's ``VirtualBus.send`` (4.x) walks its channel's list of receive queues while
    another thread may take a queue out of it: ``shutdown`` removes it under a lock the sender
    does not take, the list shifts under the walk, and the receiver after the leaver misses
    the frame - the recorder as likely as any. Measured: 1 of 200 000 frames lost with buses
    joining and leaving the channel; in the embedded rig an in-process XCP master that
    disconnected cost the log one EM_TorqueCmd, and its replay a false "the recording has
    none". This bus's ``send`` walks a copy of the list, taken in one step: a receiver that
    leaves meanwhile is given a frame no one reads, one that joins gets the next frame, as on
    a wire. The rest is python-can's ``send`` as it is (a copy per receiver, the timestamp,
    ``is_rx``, CanOperationError when a bounded queue is full)."""
    def send(msg: can.Message, timeout: float | None = None) -> None:
        bus._check_if_open()
        timestamp = msg.timestamp if bus.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in tuple(bus.channel):   # the copy: one C call under the GIL, no other thread between
            if bus_queue is bus.queue and not bus.receive_own_messages:
                continue
            msg_copy = deepcopy(msg)
            msg_copy.timestamp = timestamp
            msg_copy.channel = bus.channel_id
            msg_copy.is_rx = bus_queue is not bus.queue
            try:
                bus_queue.put(msg_copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    bus.send = send  # type: ignore[method-assign]


SKIP_MAX = 100_000   # frames a non-blocking read passes over in one call (a flood's queue, at most)


def _drain_past_filtered(bus) -> None:
    """Where python-can filters in software (virtual, udp_multicast; SocketCAN filters in the kernel),
    its ``recv(0)`` returns None at the first frame the filters refuse, frames waiting behind it or
    not: a node draining its queue with non-blocking reads would stop at a babbler's first frame.
    This bus's ``recv(0)`` passes over the refused frames to the next that passes, or None once
    the queue is empty, as a kernel-filtered socket reads."""
    orig = bus.recv

    def recv(timeout: float | None = None):
        if timeout is None or timeout > 0.0:
            return orig(timeout)
        for _ in range(SKIP_MAX):
            msg, already = bus._recv_internal(0.0)
            if msg is None:
                return None
            if already or bus._matches_filters(msg):
                return msg
        return None

    bus.recv = recv


def _socket_of(bus):
    """The kernel socket behind a python-can bus, or None (virtual buses have none)."""
    sock = getattr(bus, "socket", None)
    if sock is None:  # udp_multicast keeps its socket one level down
        sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    return sock if hasattr(sock, "getsockopt") else None


# SO_MEMINFO (Linux 3.17+, asm-generic/socket.h): the socket's memory counters, u32 each;
# the ninth (SK_MEMINFO_DROPS) counts the frames the kernel dropped because the
# receive queue was full - what SO_RXQ_OVFL would report per message.
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
SK_MEMINFO_DROPS = 8


def rx_queue_drops(bus) -> int | None:
    """Frames the kernel dropped at this bus's full receive queue since it was opened (a
    node that was starved longer than its queue lasts), or None where that cannot be read
    (no socket, or not Linux)."""
    sock = _socket_of(bus)
    if sock is None or not sys.platform.startswith("linux"):
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * (SK_MEMINFO_DROPS + 1))
    except OSError:
        return None
    if len(raw) < 4 * (SK_MEMINFO_DROPS + 1):
        return None
    return int.from_bytes(raw[4 * SK_MEMINFO_DROPS:4 * (SK_MEMINFO_DROPS + 1)], sys.byteorder)


# Python's socket module has no SO_RCVBUFFORCE; Linux's value (asm-generic/socket.h).
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def _enlarge_rcvbuf(sock, size: int, force: bool) -> int:
    """A bigger receive buffer rides out bursts (the recorder, a slow guest).

    SO_RCVBUF alone is capped at net.core.rmem_max (208 KiB by default, ~400
    frames: a recorder stalled by a chunk's compression in an emulated guest
    lost 214 of 28571 frames that way); SO_RCVBUFFORCE passes the cap where the
    process may (CAP_NET_ADMIN). Returns what the kernel granted (bytes)."""
    for opt in (SO_RCVBUFFORCE if force and sys.platform.startswith("linux") else None, socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return 0


def default_bus_available() -> bool:
    """Whether the default socketcan vcan0 can be used on this machine."""
    return socketcan_available() and interface_exists(DEFAULT["channel"])
