"""Bus options shared by every process of the rig: python-can's own (``can.cli``).

``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--data-bitrate``,
``--timing``, ``--filter``, ``--bus-kwargs`` as in ``python -m can.logger``; under
them python-can's configuration applies (``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``, ``CAN_CONFIG``, ``~/.canrc``, ``can.ini`` ...); without any,
``socketcan`` on ``vcan0``. ``resolve`` makes of them one configuration (a dict of
can.Bus keywords), ``bus_argv`` hands it to a child process, ``describe`` shows it.

python-can's ``virtual`` interface reaches only the buses of one process: a program
that would wait on it for a peer in another process is refused (``virtual_alone``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
from typing import Any

import can
import can.cli

from dbc.common.errors import OpenerError

DEFAULT = {"interface": "socketcan", "channel": "vcan0"}
MAX_BITRATE = 1_000_000  # classic CAN's highest bit rate (ISO 11898): 1 Mbit/s
# CAN FD's data phase: ISO 11898-2 transceivers are specified to 5 or 8 Mbit/s, adapters
# (PEAK, Kvaser) set up to 12; more than 16 is a typo, not a bus.
MAX_DATA_BITRATE = 16_000_000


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
    below dbc.common.cli, whose helpers every other numeric option uses.)"""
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
