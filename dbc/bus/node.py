"""How a node of the rig starts on its bus: the steps the ECU's and the plant's processes share.

Both ``python -m firmware_py`` and ``python -m vehicle_sim`` start the same way,
in the same order, so that a node that cannot start says one line and opens
nothing: the communication matrix (and its warnings), the faults it injects,
the bus configuration, the refusal of a virtual bus no other process can reach
(lock-step) or the warning for one (real time), its SecOC keys, then the bus
itself with the node's acceptance filters, and only then the lines that say
which keys it runs. What differs between the two nodes is data: the prefix of
their lines, the peer they need, the ids they consume.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Collection
from dataclasses import dataclass

import can

from dbc.bus.faults import Fault, faults_from_args, node_faults
from dbc.bus.keys import node_secoc
from dbc.bus.opening import open_bus
from dbc.bus.options import VIRTUAL_REACH, BusError, describe, resolve, virtual_alone
from dbc.codec import Codec, load_rig_codec
from dbc.secoc import SecOC

Log = Callable[[str], None]


@dataclass(frozen=True)
class Node:
    """A started node: what it prints with, runs on and was asked to inject."""

    log: Log
    codec: Codec
    faults: list[Fault]         # the faults this node applies itself (the attacks are the rig's third node's)
    cfg: dict                   # the resolved bus configuration
    secoc: SecOC | None
    bus: can.BusABC             # the bus as opened (acceptance filters set)


def node_log(args: argparse.Namespace) -> Log:
    """Status lines on stderr, none with ``--quiet``."""
    if args.quiet:
        return lambda s: None
    return lambda s: print(s, file=sys.stderr, flush=True)


def start_node(args: argparse.Namespace, side: str, peer: str, alone: str,
               consumes: Callable[[Codec], Collection[int]]) -> Node:
    """The node's bus, keys and faults from its command line. ``side``: the prefix of its lines
    ("ecu", "sim"); ``peer``: what lock-step needs on the bus ("plant", "energy manager");
    ``alone``: what it does in real time on a bus no one else reaches ("running", "driving");
    ``consumes``: the ids it reads (its acceptance filters). Raises the one-line errors of each
    step (the DBC, a fault, the bus, the keys)."""
    log = node_log(args)
    codec, warnings = load_rig_codec(args.dbc)
    for w in warnings:
        log(f"{side}: warning: {w}")
    faults = node_faults(faults_from_args(args.fault, args.scenario, codec))
    cfg = resolve(args)
    if virtual_alone(cfg):
        # Lock-step would wait for a peer no other process can be; real time runs on nothing
        # (a smoke test of the node alone): said, and let run.
        if args.mode == "lockstep":
            raise BusError(f"{VIRTUAL_REACH}: no {peer} in another process can reach {describe(cfg)}; run all "
                           f"three in one with opener run -i virtual, or share udp_multicast or vcan0 (docs/rig.md)")
        log(f"{side}: warning: {VIRTUAL_REACH}: nothing outside this process reaches {describe(cfg)}; {alone} alone")
    secoc, key_lines = node_secoc(codec, args.keys, cfg, side, log)  # a refused key file opens no bus
    bus = open_bus(cfg, consumes=consumes(codec))
    for line in key_lines:
        log(line)
    return Node(log, codec, faults, cfg, secoc, bus)


def stop_on_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT (Ctrl-C) set ``stop``: the node ends its run cleanly and reports it."""
    def _stop(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
