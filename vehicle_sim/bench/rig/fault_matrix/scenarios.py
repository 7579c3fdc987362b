"""The fault matrix's scenarios: what each injects, and the reaction expected of the rig.

A ``Scenario`` is a set of ``--fault`` specs on a cycle, its expected reaction
in words (the table's) and as checks (``Expect``); an attack's expectation is
``ATTACK``. A new row of the matrix is a new entry of ``SCENARIOS``. Its own
module: the list is read (by scripts/fault_matrix.py, scripts/attack_figures.py
and the tests) apart from running and judging it, which ``run`` and ``judge`` do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypedDict

from dbc.bus.faults import ATTACK_KINDS, parse_fault
from dbc.common.units import TICK_S
from firmware_py.core.signals import EcuMode

MODE_NAMES = {m.value: m.name.lower() for m in EcuMode}


@dataclass(frozen=True)
class Expect:
    worst_mode: EcuMode = EcuMode.NORMAL       # the worst mode the ECU must reach (and not exceed)
    safe_within: int | None = None             # ECU torque at zero within this many ticks of the fault
    plant_safe_within: int | None = None       # the plant's traction off within this many ticks
    ramp_within: int | None = 10               # SAFE_STOP entry -> torque zero (100 ms)
    completed: bool = True                     # else: a clean stop (an error naming what happened)
    stop_mentions: str = ""                    # ... whose message contains this
    recovers: bool = True                      # NORMAL again before the end
    rejected: tuple[str, ...] = ()             # reasons that must have been counted (ECU or plant)
    stator_flagged: str = ""                   # "front" / "rear": that stator reading must be flagged
    stator_within_s: float | None = None
    clamped: bool = False                      # the plant must have clamped commands beyond its envelope
    send_retries: bool = False                 # sends must have been retried
    foreign: bool = False                      # foreign frames must have been counted
    step_kept: bool = False                    # two processes, real time: no ECU overrun while the fault acts
    attack_rejected: bool = False              # every frame the attacker injected rejected, for the attack's reason
    torque_kept_nm: float | None = None        # the plant's rear torque in the window within this of an attack-free run


@dataclass(frozen=True)
class Scenario:
    name: str
    faults: tuple[str, ...]
    reaction: str                              # the expected reaction, in words
    expect: Expect
    cycle: str = "nedc"
    duration_s: float = 30.0
    strategy: str = "BM13"
    mode: str = "lockstep"
    processes: bool = False                    # needs two real processes (a kill; real-time step keeping)

    @property
    def fault_tick(self) -> int:
        return min(int(round(parse_fault(f).start_s / TICK_S)) for f in self.faults)

    @property
    def attacks(self) -> tuple[str, ...]:
        return tuple(f for f in self.faults if parse_fault(f).kind in ATTACK_KINDS)

    @property
    def end_tick(self) -> int:
        ends = [parse_fault(f).end_s for f in self.faults]
        return int(round(max(ends) / TICK_S)) if all(math.isfinite(e) for e in ends) else 10 ** 9


# What every attack must meet: each injected frame rejected for its reason (none taken), the ECU
# NORMAL, the run to its end, and the rear torque as without the attack (1 Nm: the bound we set for an attack;
# lock-step makes it 0 when nothing was taken).
class _AttackExpect(TypedDict):
    attack_rejected: bool
    torque_kept_nm: float


ATTACK: _AttackExpect = {"attack_rejected": True, "torque_kept_nm": 1.0}
# The reason a receiver drops each attack's frames, on the authenticated matrix.
ATTACK_REASONS = {"spoof": "bad_mac", "replay": "stale", "forge-stop": "bad_mac"}
# Every attack in one run: on the authenticated matrix none disturbs another (each is told apart by
# its reason, or as foreign); on the E2E-only matrix they do, so there each runs alone.
ALL_ATTACKS = ("spoof:EM_TorqueCmd@15-25", "replay:EM_TorqueCmd@15-25", "spoof:VEH_Pedals@15-25", "forge-stop@15-25",
               "spoof:EM_TorqueCmd@15-25,frame=extended", "spoof:EM_TorqueCmd@15-25,frame=error",
               "spoof:EM_TorqueCmd@15-25,frame=fd")

# NEDC at 15 s: the car cruises at 15 km/h on a positive torque - a loss of it shows.
SCENARIOS: tuple[Scenario, ...] = (
    Scenario("pedals lost 1 s", ("drop:VEH_Pedals@15-16",),
             "degraded after 3 periods, safe stop after 10, torque 0 within 100 ms; recovers",
             Expect(EcuMode.SAFE_STOP, safe_within=21, rejected=("timeout",))),
    Scenario("pedals: 2 frames lost", ("drop:VEH_Pedals@15-15.02",),
             "none: two lost frames are ridden out",
             Expect(EcuMode.NORMAL)),
    Scenario("pedals: 5 frames lost", ("drop:VEH_Pedals@15-15.05",),
             "degraded (values held), no safe stop; recovers",
             Expect(EcuMode.DEGRADED, rejected=("timeout",))),
    Scenario("rear inverter: bad CRC 0.2 s", ("badcrc:INV_R_Status@15-15.2",),
             "every frame rejected (crc); safe stop; recovers",
             Expect(EcuMode.SAFE_STOP, safe_within=21, rejected=("crc",))),
    Scenario("BMS: stale counter 0.5 s", ("stale:BMS_Status@15-15.5",),
             "rejected (counter_repeat); safe stop; recovers",
             Expect(EcuMode.SAFE_STOP, safe_within=21, rejected=("counter_repeat",))),
    Scenario("ESP: corrupted 2 s", ("corrupt:ESP_Brake@15-17",),
             "rejected (bad_mac: ESP_Brake is authenticated); substitute (no recuperation), degraded, torque kept; "
             "recovers",
             Expect(EcuMode.DEGRADED, rejected=("bad_mac",))),
    Scenario("pedals duplicated 5 s", ("duplicate:VEH_Pedals@15-20",),
             "duplicates rejected (stale: VEH_Pedals is authenticated, its freshness value used), no reaction",
             Expect(EcuMode.NORMAL, rejected=("stale",))),
    Scenario("front inverter delayed 50 ms", ("delay:INV_F_Status@15-16,ms=50",),
             "a 50 ms gap: degraded, no safe stop; late frames rejected; recovers",
             Expect(EcuMode.DEGRADED, rejected=("timeout",))),
    Scenario("front stator frozen (US06, BM5)", ("freeze:front_stator_c@10",),
             "flagged stuck after 60 s while the model moves; observer front open loop",
             Expect(EcuMode.NORMAL, stator_flagged="front", stator_within_s=75.0),
             cycle="us06", duration_s=100.0, strategy="BM5"),
    Scenario("rear stator jumps +40 K", ("jump:rear_stator_c@15,delta=40",),
             "flagged at once (rate and deviation); observer rear open loop",
             Expect(EcuMode.NORMAL, stator_flagged="rear", stator_within_s=0.3)),
    Scenario("V_DC not available 1 s", ("nan:battery_voltage_v@15-16",),
             "frames implausible: held, then safe stop; recovers",
             Expect(EcuMode.SAFE_STOP, safe_within=21, rejected=("implausible",))),
    Scenario("rear torque command +300 Nm", ("jump:torque_cmd_rear_nm@15-16,delta=300",),
             "the inverter clamps the command to its envelope",
             Expect(EcuMode.NORMAL, clamped=True)),
    Scenario("torque commands lost 0.5 s", ("drop:EM_TorqueCmd@15-15.5",),
             "plant: traction off, friction brakes only, after 3 ticks; logged; recovers",
             Expect(EcuMode.NORMAL, plant_safe_within=5)),
    Scenario("ECU transmit queue full 1 s", ("txfull:ecu@15-16,fail=2",),
             "each send retried with back-off, counted; no reaction",
             Expect(EcuMode.NORMAL, send_retries=True)),
    Scenario("plant transmit queue full 1 s", ("txfull:plant@15-16,fail=2",),
             "each send retried with back-off, counted; no reaction",
             Expect(EcuMode.NORMAL, send_retries=True)),
    Scenario("ECU silent (lock-step)", ("silence:ecu@15",),
             "the plant stops the run cleanly, naming the tick",
             Expect(EcuMode.NORMAL, completed=False, stop_mentions="tick 1500", recovers=False)),
    Scenario("bus down 0.5 s (real time)", ("busdown@15-15.5",),
             "ECU: safe stop; plant: traction off; both recover",
             Expect(EcuMode.SAFE_STOP, safe_within=21, plant_safe_within=5, rejected=("timeout",)),
             mode="realtime", duration_s=20.0),
    Scenario("2000 random frames/s for 10 s (real time)", ("noise@5-15,rate=2000",),
             "foreign frames counted, DBC ids rejected, 10 ms step kept, no reaction",
             Expect(EcuMode.NORMAL, foreign=True, rejected=("crc",), step_kept=True),
             mode="realtime", duration_s=18.0, processes=True),  # one process: the GIL, not the ECU, is judged
    Scenario("ECU killed (real time)", ("kill:ecu@10",),
             "plant: traction off after 3 ticks, friction brakes only, drives on",
             Expect(EcuMode.NORMAL, plant_safe_within=5, recovers=False),
             mode="realtime", duration_s=15.0, processes=True),
    Scenario("ECU killed (lock-step)", ("kill:ecu@15",),
             "the plant stops the run cleanly, naming the tick",
             Expect(EcuMode.NORMAL, completed=False, stop_mentions="tick 1500", recovers=False),
             processes=True),
    Scenario("plant killed (lock-step)", ("kill:plant@15",),
             "the rig reports the dead plant; the log is complete",
             Expect(EcuMode.NORMAL, completed=False, stop_mentions="plant process died", recovers=False),
             processes=True),
    # The attacks of the attack bench (tests/bench/test_attacks.py), each 10 s by a third node on the bus (attacker.py): as an attacker found
    # them on the E2E-only matrix (tests/data/opener_e2e_only.dbc), where each one worked.
    Scenario("attack: torque commands spoofed 10 s", ("spoof:EM_TorqueCmd@15-25",),
             "rear 210 Nm with the next freshness byte, a copied MAC: all rejected (plant bad_mac), torque unaffected",
             Expect(EcuMode.NORMAL, rejected=("plant bad_mac",), **ATTACK),
             duration_s=35.0),
    Scenario("attack: spoofed commands as 29-bit, error, FD frames", (
             "spoof:EM_TorqueCmd@15-25,frame=extended", "spoof:EM_TorqueCmd@15-25,frame=error",
             "spoof:EM_TorqueCmd@15-25,frame=fd"),
             "not frames of the matrix: ignored by both nodes (foreign), torque unaffected",
             Expect(EcuMode.NORMAL, rejected=("plant foreign",), **ATTACK),
             duration_s=35.0),
    Scenario("attack: torque commands replayed 10 s", ("replay:EM_TorqueCmd@15-25",),
             "2 recorded authentic frames a tick: all rejected (plant stale), torque unaffected",
             Expect(EcuMode.NORMAL, rejected=("plant stale",), **ATTACK),
             duration_s=35.0),
    Scenario("attack: pedals forged at 100 % 10 s", ("spoof:VEH_Pedals@15-25",),
             "all rejected (bad_mac), NORMAL kept, torque unaffected",
             Expect(EcuMode.NORMAL, rejected=("bad_mac",), **ATTACK),
             duration_s=35.0),
    Scenario("attack: forged STOP every tick 10 s", ("forge-stop@15-25",),
             "all rejected (sync bad_mac); the run goes on to its end",
             Expect(EcuMode.NORMAL, rejected=("sync bad_mac",), **ATTACK),
             duration_s=35.0),
    Scenario("attack: all at once (two processes)", ALL_ATTACKS,
             "the attacker a third process with a bus connection of its own, racing the ECU's process: "
             "all rejected, torque unaffected, the run goes on to its end",
             Expect(EcuMode.NORMAL, rejected=("plant bad_mac", "plant stale", "bad_mac", "sync bad_mac", "plant foreign"),
                    **ATTACK),
             duration_s=35.0, processes=True),
)


def scenario(name: str) -> Scenario:
    for s in SCENARIOS:
        if s.name == name:
            return s
    raise KeyError(name)
