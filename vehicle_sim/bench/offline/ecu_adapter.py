"""Software in the loop: the real ECU code driven in-process by the plant's sensors.

The adapter only converts units between the plant's physics (m/s, rad/s, W,
SOC 0-1) and the ECU's signals (the DBC's km/h, rpm, kW, %), and hands the ECU
the tick time; the ECU itself is unchanged from the process that runs on CAN.
"""

from __future__ import annotations

from typing import Any, cast

from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import INPUT_FIELDS, Inputs, Outputs
from vehicle_sim.loop.controller import Commands
from vehicle_sim.node.signals import sensor_signals
from vehicle_sim.plant.model import DT, Sensors


def sensors_to_inputs(s: Sensors) -> Inputs:
    """The ECU's inputs as the bus would carry them (without the bus's quantisation)."""
    sig: dict[str, Any] = sensor_signals(s)   # each value of its Inputs field's type (float, int, bool)
    for k in _NOT_INPUTS:
        del sig[k]
    return Inputs(**sig)


# The sensor signals the ECU does not take (the friction force: the brake ECU's, for the log);
# dropped from the fresh dict rather than picking the inputs out of it into a second one, a
# twentieth of a tick's work in the offline loop.
_NOT_INPUTS = tuple(k for k in sensor_signals(Sensors(*cast(Any, [0.0] * len(Sensors.__slots__))))
                    if k not in INPUT_FIELDS)  # (a zero of each field, the int ones too: only the names are wanted)


class EcuController:
    """Bench controller wrapping an EnergyManager; ``step(sensors) -> Commands``."""

    def __init__(self, em: EnergyManager, dt: float = DT) -> None:
        self.em = em
        self.dt = dt
        self.k = 0
        self.name = em.strategy
        self.last: Outputs | None = None

    def step(self, s: Sensors) -> Commands:
        out = self.em.step(sensors_to_inputs(s), self.k * self.dt)
        self.k += 1
        self.last = out
        return Commands(out.torque_cmd_front_nm, out.torque_cmd_rear_nm, out.front_clutch_close,
                        out.sync_request, out.u_f, out.torque_demand_nm)


def ecu_factory(calibration, strategy: str, predict=None):
    """make_controller for run_offline: a fresh EnergyManager per run (``predict``: a δ_p
    source replacing the calibrated network of a predictive design)."""
    return lambda plant: EcuController(EnergyManager(calibration, strategy, predict=predict))
