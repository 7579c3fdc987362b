"""What a controller hands the plant each tick: the command record.

A controller is anything with ``step(sensors) -> Commands`` (``name`` for the
report): the bench's reference controller, the ECU in-process
(``bench.offline.ecu_adapter``), or the plant node's view of an ECU on the bus
(``node.can_node``). The runner only ever sees this record.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(slots=True)
class Commands:
    torque_front_nm: float
    torque_rear_nm: float
    front_clutch_close: bool
    sync_request: bool
    u_f: float
    torque_demand_nm: float
