"""Bus options shared by every process of the rig: python-can's own (``can.cli``).

``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--data-bitrate``,
``--timing``, ``--filter``, ``--bus-kwargs`` as in ``python -m can.logger``; under
them python-can's configuration applies (``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``, ``CAN_CONFIG``, ``~/.canrc``, ``can.ini`` ...); without any,
``socketcan`` on ``vcan0``. Opening a bus that is not there is one line saying how to
make it, never a traceback.

python-can's ``virtual`` interface reaches only the buses of one process: a program
that would wait on it for a peer in another process is refused (``virtual_alone``).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import errno
import io
import math
import socket
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can
import can.cli

from dbc.errors import OpenerError

DEFAULT = {"interface": "socketcan", "channel": "vcan0"}
MAX_BITRATE = 1_000_000  # classic CAN's highest bit rate (ISO 11898): 1 Mbit/s
# CAN FD's data phase: ISO 11898-2 transceivers are specified to 5 or 8 Mbit/s, adapters
# (PEAK, Kvaser) set up to 12; more than 16 is a typo, not a bus.
MAX_DATA_BITRATE = 16_000_000
SETUP_HINT = "create it with: sudo scripts/setup_vcan.sh (or name another bus with -i/-c)"
# The namespace attributes python-can's add_bus_arguments sets (create_bus_from_namespace's keywords).
NAMESPACE_KEYS = ("channel", "interface", "bitrate", "fd", "data_bitrate", "can_filters", "timing")


class BusError(OpenerError, RuntimeError):
    """A bus that cannot be opened; the message is one line."""


def add_bus_args(p: argparse.ArgumentParser) -> None:
    """python-can's bus options (can.cli.add_bus_arguments, with --filter), made to fit a program
    whose errors are one line and whose stdout may be JSON: -b and --data-bitrate in their ranges,
    and --filter/--timing neither print at parse time nor end in a traceback on a bad value."""
    can.cli.add_bus_arguments(p, filter_arg=True, group_title="bus (python-can's options; docs/rig.md)")
    for a in p._actions:  # argparse keeps no public handle on the actions a helper added
        if a.dest == "bitrate":
            a.type = _rate("bitrate", MAX_BITRATE)
            a.help = f"bit rate in bit/s, 1..{MAX_BITRATE} (ignored by virtual buses)"
        elif a.dest == "data_bitrate":
            a.type = _rate("data bit rate", MAX_DATA_BITRATE)
            a.help = f"CAN FD: the data phase's bit rate in bit/s, 1..{MAX_DATA_BITRATE}"
        elif a.dest == "interface":
            a.metavar = "IFACE"  # the usage line, not python-can's two dozen choices (still checked)
            a.help = f"python-can interface, one of {', '.join(a.choices or ())} (default socketcan, or python-can's config)"
        elif a.dest == "channel":
            a.help = "channel (default vcan0; for virtual and udp_multicast: any name / a multicast group)"
        elif a.dest in ("can_filters", "timing"):
            a.__class__ = _quiet(type(a))
            if a.dest == "can_filters":  # python-can's help is written for its own formatter ("R|...")
                a.metavar = "ID:MASK"
                a.help = ("receive filters, hex: ID:MASK passes a frame whose id & MASK == ID & MASK, "
                          "ID~MASK one whose id & MASK != ID & MASK (e.g. --filter 100:7FC 200:7F0)")


def _quiet(action_cls: type) -> type:
    """python-can's --filter and --timing actions print what they parsed to stdout (a --json
    command's stdout is one JSON object) and let a ValueError out (int('zz', 16)): a traceback."""
    class Quiet(action_cls):
        def __call__(self, parser, namespace, values, option_string=None):
            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    super().__call__(parser, namespace, values, option_string)
            except (ValueError, TypeError) as exc:
                raise argparse.ArgumentError(self, f"cannot read {' '.join(map(str, values or []))[:60]!r}: {exc}") from None
    Quiet.__name__ = f"Quiet{action_cls.__name__}"
    return Quiet


def _rate(what: str, hi: int):
    """The argparse ``type`` of -b / --data-bitrate: a whole number of bit/s in 1..hi. (dbc sits
    below firmware_py.shell, whose helpers every other numeric option uses.)"""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = 0
        if not 1 <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be a whole number of bit/s in 1..{hi}, got {text[:40]!r}")
        return v
    parse.__name__ = what
    return parse


def given(args: argparse.Namespace | None) -> dict[str, Any]:
    """What the command line named, mapped as can.cli.create_bus_from_namespace maps it (its
    options default to argparse.SUPPRESS: an option not given is no attribute at all)."""
    out: dict[str, Any] = {}
    if args is None:
        return out
    ns = vars(args)
    for key in NAMESPACE_KEYS:
        if ns.get(key) is not None:
            out[key] = ns[key]
    out.update(ns.get("bus_kwargs") or {})
    return out


def configured(args: argparse.Namespace | None = None) -> dict[str, Any] | None:
    """The bus the user named (arguments, then python-can's config sources), or None."""
    named = given(args)
    try:
        loaded = can.util.load_config(config=dict(named))
    except can.CanInterfaceNotImplementedError as exc:
        if '"None"' not in str(exc):
            raise BusError(f"bus configuration: {_one_line(exc)}") from None
        if not named:
            return None  # nothing named anywhere
        named.setdefault("interface", DEFAULT["interface"])
        try:
            loaded = can.util.load_config(config=dict(named))
        except Exception as exc2:
            raise BusError(f"bus configuration: {_one_line(exc2)}") from None
    except Exception as exc:
        raise BusError(f"bus configuration: {_one_line(exc)}") from None
    cfg: dict[str, Any] = dict(loaded)
    for key, hi in (("bitrate", MAX_BITRATE), ("data_bitrate", MAX_DATA_BITRATE)):
        rate = cfg.get(key)
        if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int) or not 1 <= rate <= hi):
            raise BusError(f"bus configuration: {key} {rate!r} is not a whole number of bit/s in 1..{hi}")
    if cfg.get("bitrate") is None:
        cfg.pop("bitrate", None)
    cfg.setdefault("interface", DEFAULT["interface"])
    if cfg.get("channel") is None:
        cfg["channel"] = DEFAULT["channel"] if cfg["interface"] == "socketcan" else 0
    return cfg


def resolve(args: argparse.Namespace | None = None) -> dict[str, Any]:
    return configured(args) or dict(DEFAULT)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# The raw bit-timing keys a config file may hold; python-can makes them its "timing" object.
_TIMING_KEYS = {"f_clock", "brp", "tseg1", "tseg2", "sjw", "nof_samples", "nom_brp", "nom_tseg1", "nom_tseg2",
                "nom_sjw", "data_brp", "data_tseg1", "data_tseg2", "data_sjw"}


def _kwarg_text(v: Any) -> str | None:
    """``v`` as --bus-kwargs writes it so that python-can's cast_from_string reads ``v`` back, or None."""
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return None
        r = repr(v)
        if "." not in r:  # 1e-05: cast_from_string reads a float only with a point in it
            mant, _, exp = r.partition("e")
            r = f"{mant}.0e{exp}" if exp else f"{mant}.0"
        return r
    if isinstance(v, str) and v and not any(c.isspace() for c in v):
        return v if not isinstance(can.util.cast_from_string(v), (int, float, bool)) else None
    return None


def bus_argv(cfg: dict[str, Any]) -> list[str]:
    """The resolved bus as python-can's options, for a child process: it opens the same bus.

    What cannot be written as an option (a kwarg with a space in it, a list from CAN_CONFIG)
    came from a config source, and the child, with the same environment, reads that itself."""
    rest = dict(cfg)
    out = ["-i", str(rest.pop("interface")), "-c", str(rest.pop("channel"))]
    if rest.get("bitrate") is not None:
        out += ["-b", str(rest.pop("bitrate"))]
    if rest.get("fd") is True:
        rest.pop("fd")
        out.append("--fd")
    if rest.get("data_bitrate") is not None:
        out += ["--data-bitrate", str(rest.pop("data_bitrate"))]
    timing = rest.pop("timing", None)
    if timing is not None:
        out += ["--timing", *(f"{k}={v}" for k, v in timing.items())]
        rest = {k: v for k, v in rest.items() if k not in _TIMING_KEYS}
    filters = rest.pop("can_filters", None)
    if isinstance(filters, list) and filters and all(isinstance(f, dict) and set(f) == {"can_id", "can_mask"}
                                                     for f in filters):
        out += ["--filter", *(f"{f['can_id']:X}:{f['can_mask']:X}" for f in filters)]
    kw = [f"{k}={t}" for k, v in rest.items() if v is not None and (t := _kwarg_text(v)) is not None]
    if kw:
        out += ["--bus-kwargs", *kw]
    return out


def is_fd(cfg: dict[str, Any], bus=None) -> bool:
    """Whether the bus is CAN FD: the opened bus's protocol where there is one, else the config."""
    if bus is not None:
        proto = getattr(bus, "protocol", None)
        if proto is not None:
            return proto in (can.CanProtocol.CAN_FD, can.CanProtocol.CAN_FD_NON_ISO)
    return bool(cfg.get("fd"))


def describe(cfg: dict[str, Any], bus=None) -> str:
    """``interface:channel``, then in brackets what else was set (bit rates, CAN FD - read off
    the opened ``bus`` where given -, timing, filters, keyword arguments): what a user sees of it."""
    extra = []
    if cfg.get("bitrate"):
        extra.append(f"{cfg['bitrate']} bit/s")
    if is_fd(cfg, bus):
        extra.append("CAN FD" + (f", data {cfg['data_bitrate']} bit/s" if cfg.get("data_bitrate") else ""))
    if cfg.get("timing") is not None:
        extra.append("timing " + " ".join(f"{k}={v}" for k, v in cfg["timing"].items()))
    if cfg.get("can_filters"):
        extra.append(f"{len(cfg['can_filters'])} filter{'s' * (len(cfg['can_filters']) > 1)}")
    skip = {"interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "can_filters"}
    if cfg.get("timing") is not None:
        skip |= _TIMING_KEYS
    extra += [f"{k}={v}" for k, v in cfg.items() if k not in skip and v is not None]
    return f"{cfg.get('interface')}:{cfg.get('channel')}" + (f" ({', '.join(extra)})" if extra else "")


def is_virtual(cfg: dict[str, Any] | None) -> bool:
    return cfg is not None and cfg.get("interface") == "virtual"


def virtual_alone(cfg: dict[str, Any] | None) -> bool:
    """Whether ``cfg`` is python-can's virtual bus and no bus of this process is on its channel:
    then nothing can ever be heard on it (the virtual bus reaches only within one process)."""
    if cfg is None or not is_virtual(cfg):
        return False
    from can.interfaces import virtual

    with virtual.channels_lock:
        return not virtual.channels.get(cfg.get("channel"))  # type: ignore[arg-type]  # a channel is any hashable


VIRTUAL_REACH = "python-can's virtual bus reaches only within one process"


def interface_exists(name: str) -> bool:
    return Path("/sys/class/net", name).exists()


def socketcan_available() -> bool:
    try:
        s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


CAN_INV_FILTER = 0x20000000   # linux/can.h: a filter that passes what does not match (``ID~MASK``)
STD_MASK = 0x7FF              # an 11-bit identifier, all of it


def _passes(fid: int, f: dict[str, Any]) -> bool:
    """Whether a classic frame with id ``fid`` passes one python-can filter (the kernel's reading)."""
    can_id, mask = int(f["can_id"]), int(f["can_mask"])
    if f.get("extended") is True:
        return False
    hit = ((can_id ^ fid) & mask & 0x1FFFFFFF) == 0
    return hit != bool(can_id & CAN_INV_FILTER)


def receive_ids(codec, nodes: Iterable[str]) -> set[int]:
    """The DBC's receive list of ``nodes``: the ids of every message one of whose signals one of
    them receives, and that none of them sends (``codec``: a dbc.codec Codec, its cantools db)."""
    nodes = set(nodes)
    return {m.frame_id for m in codec.db.messages
            if not nodes & set(m.senders) and any(nodes & set(s.receivers) for s in m.signals)}


def passes_filters(fid: int, filters: list[dict[str, Any]] | None) -> bool:
    """Whether a classic frame with id ``fid`` gets through ``filters`` (none: everything does)."""
    return not filters or any(_passes(fid, f) for f in filters)


def node_filters(consumes: Iterable[int], user: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """The acceptance filters of a node that reads exactly ``consumes`` (11-bit ids), each an exact
    match on a classic frame; with the user's ``--filter`` both apply: of the node's ids those the
    user's filters pass (an id the user filtered out stays out). Never empty: a node whose every id
    was filtered away gets one filter no frame matches rather than none (python-can's "everything")."""
    ids = sorted({int(i) for i in consumes})
    if user:
        ids = [i for i in ids if passes_filters(i, user)]
    if not ids:
        return [{"can_id": 0, "can_mask": 0x1FFFFFFF, "extended": True}]  # only extended id 0: nothing of the matrix
    return [{"can_id": i, "can_mask": STD_MASK, "extended": False} for i in ids]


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
    return bus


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


def default_bus_available() -> bool:
    """Whether the default socketcan vcan0 can be used on this machine."""
    return socketcan_available() and interface_exists(DEFAULT["channel"])
