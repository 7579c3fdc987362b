"""Fault injection on the bus: the faults a node is told to apply, read and checked.

``FaultyBus`` (dbc.bus.faulty) applies them to what a node sends.

A fault is ``KIND[:TARGET][@START[-END]][,key=value...]`` (times in seconds of
the node's own clock: ticks x 10 ms in lock-step, steps x 10 ms in real time),
or an entry ``[[fault]]`` of a TOML scenario file with the same keys
(``kind``, ``target``, ``start_s``, ``end_s`` and the parameters). Each node
applies the faults that concern what *it* sends (a message it sends, a signal
in such a message, itself), so the same list can be handed to both:

| kind | target | what happens to the frames |
|---|---|---|
| drop | message | not sent |
| delay | message | sent ``ms`` later (default 50) |
| duplicate | message | sent twice |
| corrupt | message | one data bit flipped after the CRC was computed |
| badcrc | message | CRC byte inverted (an authenticated message: the MAC's last byte) |
| stale | message | alive counter stuck at its last value (authenticated: the last freshness value, signed again) |
| freeze | signal | the signal keeps the value it had when the fault began (or ``value``), valid E2E: a stuck sensor |
| jump | signal | ``delta`` added to the signal, valid E2E: a jumping sensor |
| nan | signal | the signal 'not available' (its SNA raw value), valid E2E |
| kill | ecu / plant | the node dies (SIGKILL of its process; in one process: it falls silent) |
| silence | ecu / plant | everything the node sends is lost |
| busdown | - | the bus is down: sends fail (ENETDOWN), a receive reports it once, then nothing is received |
| txfull | ecu / plant | the transmit queue is full: each send fails ``fail`` times (default 2) before it goes |
| noise | - | ``rate`` random frames a second (default 2000), random ids, lengths and data, sent by the plant |
| spoof | message | a third node forges the message every tick: ``value`` in its attacked signal, ``frame`` classic / extended / error / fd |
| replay | message | a third node re-sends authentic frames it recorded before the window, ``per_tick`` a tick (default 2) |
| forge-stop | - | a third node forges a SIM_Sync STOP (at the start; with an end, every tick until it) |
| copy | message | a third node re-sends every frame of the message it sees, unchanged, ``times`` times (default 1) |

The last four are attacks: no node of the rig applies them to what it sends;
the rig's attacker node (vehicle_sim/bench/rig/attacker.py), on the same bus,
runs them (``attack_faults``), scheduled by the plant's tick it reads on the
bus. ``SPOOF_SIGNALS`` names the signal a spoof of a message forges and its
default value (another message: its first signal, at its maximum).

Every value is checked when the fault is read, so a bad one is refused in one
line before a node starts: times lie in 0..86400 s (a day; the end after the
start, or left out), and each kind takes only its own parameters, within
``PARAMS``: ``ms`` in (0, 10000], ``fail`` a whole number in [1, 1000],
``rate`` in (0, 10000] frames/s (what a 500 kbit/s bus carries), ``seed`` a
whole number in [0, 2^32-1], ``delta`` and ``value`` in [-1e6, 1e6],
``per_tick`` a whole number in [1, 8], ``frame`` one of ``FRAME_KINDS``; at most
``MAX_FAULTS`` (100) faults. A signal fault's target is a signal the DBC has,
other than the E2E ones (use badcrc or stale on those).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from dbc.codec import E2E_SIGNALS, SECOC_SIGNALS
from dbc.common.errors import OpenerError
from dbc.common.tomlfile import load_toml

if TYPE_CHECKING:
    pass

if TYPE_CHECKING:
    pass

KINDS = ("drop", "delay", "duplicate", "corrupt", "badcrc", "stale", "freeze", "jump", "nan", "kill", "silence",
         "busdown", "txfull", "noise", "spoof", "replay", "forge-stop", "copy")
MESSAGE_KINDS = {"drop", "delay", "duplicate", "corrupt", "badcrc", "stale"}
SIGNAL_KINDS = {"freeze", "jump", "nan"}
NODE_KINDS = {"kill", "silence", "txfull"}
BUS_KINDS = {"busdown", "noise"}
ATTACK_KINDS = {"spoof", "replay", "forge-stop", "copy"}   # run by a third node on the bus, not by the ECU or the plant
NODES = ("ecu", "plant")
# What a spoof of a message forges by default: the signal that does the harm, at the value that does it
# (the rear motor's 210 Nm envelope, the accelerator floored).
SPOOF_SIGNALS = {"EM_TorqueCmd": ("torque_cmd_rear_nm", 210.0), "VEH_Pedals": ("accel_pedal_pct", 100.0)}
# How a spoofed frame goes on the bus: a classic 11-bit data frame, or the same id and bytes as a
# 29-bit (extended) frame, an error frame or a CAN FD frame - kinds of frame the matrix has no message of.
FRAME_KINDS = ("classic", "extended", "error", "fd")
MAX_PER_TICK = 8              # replayed frames per tick: 8 x 100 ticks/s is 800 frames/s, a sixth of the bus
MAX_COPIES = 10               # copies of each frame seen: a handshake copied ten times is a storm, not a flood


class FaultError(OpenerError, ValueError):
    """A fault specification or scenario file that cannot be used; one line."""


@dataclass(frozen=True)
class Fault:
    kind: str
    target: str = ""
    start_s: float = 0.0
    end_s: float = math.inf
    params: dict = field(default_factory=dict)

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def describe(self) -> str:
        when = f"@{self.start_s:g}" + ("" if math.isinf(self.end_s) else f"-{self.end_s:g}")
        extra = "".join(f",{k}={v}" for k, v in sorted(self.params.items()))
        return f"{self.kind}{':' + self.target if self.target else ''}{when}{extra}"


# Bounds of every time and parameter (parse_fault and load_scenario refuse anything else at start,
# in one line, before a node runs; the docs/robustness.md table says why each).
MAX_FAULT_TIME_S = 86400.0    # a day: the longest shipped cycle is 2474 s, a track run ~10 min
MAX_FAULTS = 100              # per node; every frame sent checks each (the fault matrix uses 1 or 2)
MAX_NOISE_RATE = 10000.0      # frames/s: the most a 500 kbit/s bus carries (~47-bit frames: ~10600/s)
MAX_DELAY_MS = 10000.0        # 10 s of frames held back: ~1000 frames at the rig's 100 frames/s per message
MAX_TX_FAILS = 1000           # sends refused per frame: far past the sender's 5 tries (dbc.bus.frames.BACKOFF_S)
MAX_SIGNAL_VALUE = 1e6        # |delta| of jump, |value| of freeze: wider than any signal of opener.dbc
                              # (the largest, friction_brake_force_n, reaches 20460 N); saturated on encode
MAX_SEED = 2**32 - 1

# kind -> {parameter: (lowest, highest, integer?, what)}; a kind not here takes none.
PARAMS: dict[str, dict[str, tuple[float, float, bool, str]]] = {
    "delay": {"ms": (0.0, MAX_DELAY_MS, False, "ms the frames are held back (> 0)")},
    "txfull": {"fail": (1, MAX_TX_FAILS, True, "failed sends per frame")},
    "noise": {"rate": (0.0, MAX_NOISE_RATE, False, "frames a second (> 0)"),
              "seed": (0, MAX_SEED, True, "the noise's random seed")},
    "jump": {"delta": (-MAX_SIGNAL_VALUE, MAX_SIGNAL_VALUE, False, "added to the signal")},
    "freeze": {"value": (-MAX_SIGNAL_VALUE, MAX_SIGNAL_VALUE, False, "the value held")},
    "spoof": {"value": (-MAX_SIGNAL_VALUE, MAX_SIGNAL_VALUE, False, "the forged signal's value")},
    "replay": {"per_tick": (1, MAX_PER_TICK, True, "recorded frames re-sent a tick")},
    "copy": {"times": (1, MAX_COPIES, True, "copies of each frame seen")},
}
# kind -> {parameter: the words it takes}: parameters that are names, not numbers.
CHOICES: dict[str, dict[str, tuple[str, ...]]] = {"spoof": {"frame": FRAME_KINDS}}
_OPEN_LOW = {("delay", "ms"), ("noise", "rate")}  # these exclude their lowest value


def _q(text, n: int = 80) -> str:
    """User text inside a one-line message: control characters escaped, long text cut."""
    s = repr(str(text))[1:-1]
    return s if len(s) <= n else s[:n] + "..."


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _num(where: str, key: str, raw) -> float:
    if isinstance(raw, bool):
        raise FaultError(f"{where}: {_q(key)} must be a number, got {raw!r}")
    try:
        return float(raw)
    except (TypeError, ValueError, OverflowError):
        raise FaultError(f"{where}: {_q(key)} must be a number, got {_q(repr(raw))}") from None


def parse_fault(spec: str, codec=None) -> Fault:
    where = f"fault '{_q(spec)}'"
    s = spec.strip()
    parts = s.split(",")
    head, opts = parts[0], parts[1:]
    when = ""
    if "@" in head:
        head, when = head.split("@", 1)
    kind, _, target = head.partition(":")
    kind = kind.strip().lower()
    if kind not in KINDS:
        raise FaultError(f"{where}: unknown kind '{_q(kind)}' (kinds: {', '.join(KINDS)})")
    start, end = 0.0, math.inf
    if when:
        a, sep, b = when.partition("-")
        start = _num(where, "start", a)
        end = _num(where, "end", b) if sep and b else math.inf   # "@5" and "@5-": from 5 s on
        if end <= start:
            raise FaultError(f"{where}: the end {end:g} s is not after the start {start:g} s")
    params = {}
    for o in opts:
        k, sep, v = o.partition("=")
        if not sep:
            raise FaultError(f"{where}: expected key=value, got '{_q(o)}'")
        k = k.strip()
        params[k] = v.strip() if k in CHOICES.get(kind, {}) else _num(where, k, v)
    f = Fault(kind, target.strip(), start, end, params)
    _validate(f, where, codec)
    return f


def _validate(f: Fault, where: str, codec) -> None:
    if f.kind in NODE_KINDS and f.target not in NODES:
        raise FaultError(f"{where}: {f.kind} needs a node, ecu or plant")
    if (f.kind in BUS_KINDS or f.kind == "forge-stop") and f.target:
        raise FaultError(f"{where}: {f.kind} takes no target")
    if f.kind in ("spoof", "replay", "copy") and not f.target:
        raise FaultError(f"{where}: {f.kind} needs a message (e.g. {f.kind}:EM_TorqueCmd)")
    _check_times(f, where)
    _check_params(f, where)
    if codec is None:
        return
    if (f.kind in MESSAGE_KINDS or f.kind in ("spoof", "replay", "copy")) and f.target not in codec.by_name:
        raise FaultError(f"{where}: no message '{_q(f.target)}' in the DBC")
    if f.kind == "spoof" and not spoof_signal(codec[f.target]):
        raise FaultError(f"{where}: {f.target} has no signal to forge")
    if f.kind in SIGNAL_KINDS:
        if not any(f.target in m.signal_names for m in codec.messages):
            raise FaultError(f"{where}: no signal '{_q(f.target)}' in the DBC")
        if f.target in ("e2e_crc", "e2e_counter"):
            raise FaultError(f"{where}: {f.target} is filled in after the signals (use badcrc or stale on the message)")


def _check_times(f: Fault, where: str) -> None:
    if not (math.isfinite(f.start_s) and 0.0 <= f.start_s <= MAX_FAULT_TIME_S):
        raise FaultError(f"{where}: the start {f.start_s:g} s must lie in 0..{MAX_FAULT_TIME_S:g} s")
    if not (f.end_s == math.inf or (math.isfinite(f.end_s) and f.end_s <= MAX_FAULT_TIME_S)):
        raise FaultError(f"{where}: the end {f.end_s:g} s must lie in 0..{MAX_FAULT_TIME_S:g} s "
                         "(or be left out: no end)")
    if f.end_s <= f.start_s:
        raise FaultError(f"{where}: the end {f.end_s:g} s is not after the start {f.start_s:g} s")


def _check_params(f: Fault, where: str) -> None:
    allowed = PARAMS.get(f.kind, {})
    words = CHOICES.get(f.kind, {})
    for key, v in f.params.items():
        if key in words:
            if v not in words[key]:
                raise FaultError(f"{where}: {key}={_q(v)} is not one of {', '.join(words[key])}")
            continue
        if key not in allowed:
            takes = ", ".join([*allowed, *words]) if allowed or words else "none"
            raise FaultError(f"{where}: {f.kind} has no parameter '{_q(key)}' (parameters: {takes})")
        lo, hi, integer, what = allowed[key]
        low_ok = v > lo if (f.kind, key) in _OPEN_LOW else v >= lo
        if not (math.isfinite(v) and low_ok and v <= hi) or (integer and not float(v).is_integer()):
            rng = f"{'(' if (f.kind, key) in _OPEN_LOW else '['}{_fmt(lo)}, {_fmt(hi)}]"
            raise FaultError(f"{where}: {key}={v:g} is out of range: {what}, {'a whole number ' if integer else ''}"
                             f"in {rng}")


def load_scenario(path: str | Path, codec=None) -> list[Fault]:
    path = Path(path)
    data = load_toml(path, "scenario file", FaultError)  # size cap, nesting depth, integer range: one line
    entries = data.get("fault")
    if not isinstance(entries, list) or not entries:
        raise FaultError(f"{path}: expected one or more [[fault]] tables")
    if len(entries) > MAX_FAULTS:
        raise FaultError(f"{path}: {len(entries)} faults, more than {MAX_FAULTS}")
    out = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or "kind" not in e:
            raise FaultError(f"{path}: fault {i + 1}: needs a kind")
        where = f"{path}: fault {i + 1}"
        kind = str(e["kind"]).lower()
        if kind not in KINDS:
            raise FaultError(f"{where}: unknown kind '{_q(kind)}'")
        target = e.get("target", "")
        if not isinstance(target, str):
            raise FaultError(f"{where}: target must be a name, got {_q(repr(target))}")
        params = {k: v if k in CHOICES.get(kind, {}) else _num(where, k, v)
                  for k, v in e.items() if k not in ("kind", "target", "start_s", "end_s")}
        f = Fault(kind, target, _num(where, "start_s", e.get("start_s", 0.0)),
                  _num(where, "end_s", e.get("end_s", math.inf)), params)
        if f.end_s <= f.start_s:
            raise FaultError(f"{where}: end_s is not after start_s")
        _validate(f, where, codec)
        out.append(f)
    return out


def spoof_signal(m) -> tuple[str, float] | None:
    """(signal, default value) a spoof of message ``m`` forges: SPOOF_SIGNALS, else its first
    signal that is neither protection nor authentication, at its largest value; None: it has none."""
    if m.name in SPOOF_SIGNALS and SPOOF_SIGNALS[m.name][0] in m.signal_names:
        return SPOOF_SIGNALS[m.name]
    for sp in m.signals:
        if sp.name not in E2E_SIGNALS and sp.name not in SECOC_SIGNALS:
            return sp.name, sp.raw_max * sp.scale + sp.offset if sp.scale > 0 else sp.raw_min * sp.scale + sp.offset
    return None


def attack_faults(faults: list[Fault]) -> list[Fault]:
    """The attacks among ``faults``: what the rig's third node runs."""
    return [f for f in faults if f.kind in ATTACK_KINDS]


def node_faults(faults: list[Fault]) -> list[Fault]:
    """The faults a node of the rig applies itself (everything but the attacks)."""
    return [f for f in faults if f.kind not in ATTACK_KINDS]


def faults_from_args(specs: list[str] | None, scenario: str | Path | None, codec) -> list[Fault]:
    if len(specs or []) > MAX_FAULTS:
        raise FaultError(f"{len(specs or [])} --fault options, more than {MAX_FAULTS}")
    faults = [parse_fault(s, codec) for s in (specs or [])]
    if scenario:
        faults += load_scenario(scenario, codec)
    if len(faults) > MAX_FAULTS:
        raise FaultError(f"{len(faults)} faults (--fault and --scenario together), more than {MAX_FAULTS}")
    return faults
