"""Bus options shared by every process of the rig, in python-can's own conventions.

``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` as in ``python -m can.logger``;
without them python-can's configuration applies (``CAN_INTERFACE``,
``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG``, ``~/.canrc`` ...); without
any, ``socketcan`` on ``vcan0``. Opening a bus that is not there is one line
saying how to make it, never a traceback.
"""

from __future__ import annotations

import argparse
import errno
import socket
import sys
import time
from pathlib import Path
from typing import Any

import can

from dbc.errors import OpenerError

DEFAULT = {"interface": "socketcan", "channel": "vcan0"}
MAX_BITRATE = 1_000_000  # classic CAN's highest bit rate (ISO 11898): 1 Mbit/s
SETUP_HINT = "create it with: sudo scripts/setup_vcan.sh (or name another bus with -i/-c)"


class BusError(OpenerError, RuntimeError):
    """A bus that cannot be opened; the message is one line."""


def add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("bus (python-can)")
    g.add_argument("-i", "--interface", help="python-can interface (default socketcan, or python-can's config)")
    g.add_argument("-c", "--channel", help="channel (default vcan0)")
    g.add_argument("-b", "--bitrate", type=_bitrate, help=f"bitrate in bit/s, 1..{MAX_BITRATE} (ignored by virtual buses)")


def _bitrate(text: str) -> int:
    """The argparse ``type`` of -b: a whole number of bit/s in 1..MAX_BITRATE. (dbc sits below
    firmware_py.shell, whose helpers every other numeric option uses; this is its only one.)"""
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= MAX_BITRATE:
        raise argparse.ArgumentTypeError(f"must be a whole number of bit/s in 1..{MAX_BITRATE}, got {text[:40]!r}")
    return v


def configured(args: argparse.Namespace | None = None) -> dict[str, Any] | None:
    """The bus the user named (arguments, then python-can's config sources), or None."""
    given: dict[str, Any] = {}
    if args is not None:
        if getattr(args, "interface", None):
            given["interface"] = args.interface
        if getattr(args, "channel", None):
            given["channel"] = args.channel
        if getattr(args, "bitrate", None):
            given["bitrate"] = args.bitrate
    try:
        cfg = can.util.load_config(config=dict(given))
    except can.CanInterfaceNotImplementedError as exc:
        if '"None"' not in str(exc):
            raise BusError(f"bus configuration: {exc}") from None
        if not given:
            return None  # nothing named anywhere
        given.setdefault("interface", DEFAULT["interface"])
        try:
            cfg = can.util.load_config(config=dict(given))
        except Exception as exc2:
            raise BusError(f"bus configuration: {exc2}") from None
    except Exception as exc:
        raise BusError(f"bus configuration: {exc}") from None
    cfg = dict(cfg)
    rate = cfg.get("bitrate")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int) or not 1 <= rate <= MAX_BITRATE):
        raise BusError(f"bus configuration: bitrate {rate!r} is not a whole number of bit/s in 1..{MAX_BITRATE}")
    cfg.setdefault("interface", DEFAULT["interface"])
    if cfg.get("channel") is None:
        cfg["channel"] = DEFAULT["channel"] if cfg["interface"] == "socketcan" else 0
    return cfg


def resolve(args: argparse.Namespace | None = None) -> dict[str, Any]:
    return configured(args) or dict(DEFAULT)


def describe(cfg: dict[str, Any]) -> str:
    return f"{cfg.get('interface')}:{cfg.get('channel')}"


def interface_exists(name: str) -> bool:
    return Path("/sys/class/net", name).exists()


def socketcan_available() -> bool:
    try:
        s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


def open_bus(cfg: dict[str, Any], receive_own_messages: bool = False, rcvbuf: int = 4 << 20, recorder: bool = False):
    """python-can bus for ``cfg``; BusError with a one-line reason when it cannot be opened.

    ``recorder``: a listener that must lose nothing gets its receive buffer past
    net.core.rmem_max where it may. The nodes do not: under a flood a deep queue
    only hands a real-time ECU stale frames late (a 2000 frames/s flood then
    degraded it), where a shallow one drops the excess."""
    cfg = dict(cfg)
    interface = cfg.pop("interface")
    channel = cfg.pop("channel")
    if interface == "socketcan":
        if not socketcan_available():
            raise BusError(f"this kernel has no SocketCAN support (AF_CAN unavailable): cannot use {channel}; "
                           "on such a machine run inside scripts/vcan_vm.sh, or use -i virtual")
        if not interface_exists(str(channel)):
            raise BusError(f"no CAN interface '{channel}' on this machine: {SETUP_HINT}")
    try:
        bus = can.Bus(interface=interface, channel=channel, receive_own_messages=receive_own_messages, **cfg)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        if isinstance(exc, OSError) and exc.errno == errno.ENODEV:
            reason = f"no such device '{channel}': {SETUP_HINT}"
        raise BusError(f"cannot open {interface}:{channel}: {reason}") from None
    sock = _socket_of(bus)
    if sock is not None and rcvbuf:
        bus.rcvbuf_bytes = _enlarge_rcvbuf(sock, rcvbuf, force=recorder)
    return bus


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


class SendStats:
    """What a node's send path went through: retries after a full transmit queue, frames given up."""

    __slots__ = ("retries", "dropped", "errors", "congested_until")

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


def default_bus_available() -> bool:
    """Whether the default socketcan vcan0 can be used on this machine."""
    return socketcan_available() and interface_exists(DEFAULT["channel"])
