"""The switch predictor's data set (thesis §3.3, §3.3.2): simulated runs -> (features, δ_p target).

A trace is what the ECU itself saw and decided at every 10 ms step of a
suboptimal (BM2) run: accelerator pedal, torque demand, motor speed, road
inclination and the requested mode (two motors or one). At every requested
mode change, step j = i+1, the sample is

* features (fig. 3.16): the operating point at i+1 and its differences to i;
* target δ_p (eq. 3.8-3.11): over the horizon j .. j+N-1 (N steps = the
  interval / 10 ms), 1 if the new mode holds the strict majority of the steps
  (the switch pays), 0 if the driver is back in the old one "collectively".

Changes whose horizon runs past the end of the run are left out: their target
is unknown. Classes are balanced by drawing the larger one down to the size
of the smaller (§3.3.2: "limit all input samples to the same amount for each
class"); inputs are min-max normalised per channel (eq. 3.23) with the
training set's bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbc.common.units import TICK_S as DT
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.predictor import FEATURES, features, normalise  # noqa: F401  (normalise: one definition, the ECU's)
from vehicle_sim.bench.offline.ecu_adapter import EcuController, sensors_to_inputs
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.driving.driver import DriverParams
from vehicle_sim.loop.controller import Commands
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.parameters import load_params

SOURCE_DESIGN = "BM2"


@dataclass
class Trace:
    cycle: str
    seed: int
    t: np.ndarray
    pedal: np.ndarray      # accelerator pedal [%]
    torque: np.ndarray     # torque demand M_2EM [Nm]
    speed: np.ndarray      # motor speed (rear, = axle) [rpm]
    grade: np.ndarray      # road inclination [%]
    two: np.ndarray        # requested mode: True = two motors (C_2EM), False = one (C_1EM)


def change_steps(two: np.ndarray) -> np.ndarray:
    """Steps j (= i+1) at which the requested mode differs from the step before."""
    two = np.asarray(two, dtype=bool)
    return np.flatnonzero(two[1:] != two[:-1]) + 1


def delta_p_targets(two: np.ndarray, steps: np.ndarray, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(steps kept, targets): eq. 3.8-3.10 over j .. j+N-1 for each change at j.

    With ξ = 1 for a step in the new mode, α = Σξ and β = N - α; the switch is
    recommended (target 1) iff α > β. A horizon past the end: no sample."""
    two = np.asarray(two, dtype=bool)
    steps = np.asarray(steps, dtype=int)
    steps = steps[steps + n_steps <= len(two)]
    csum = np.concatenate([[0], np.cumsum(two)])
    n_two = csum[steps + n_steps] - csum[steps]          # steps in C_2EM within the horizon
    new_two = two[steps]
    alpha = np.where(new_two, n_two, n_steps - n_two)    # steps in the new mode
    return steps, (alpha > n_steps - alpha).astype(float)


def samples(trace: Trace, horizon_s: float, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) of one trace: features at every requested change and their δ_p targets."""
    n = int(round(horizon_s / dt))
    steps, y = delta_p_targets(trace.two, change_steps(trace.two), n)
    p, m, s, g = trace.pedal, trace.torque, trace.speed, trace.grade
    X = np.array([features(p[j], m[j], s[j], g[j], p[j - 1], m[j - 1], s[j - 1]) for j in steps],
                 dtype=float).reshape(-1, len(FEATURES))
    return X, y


def balance(X: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Both classes drawn to the size of the smaller one (without replacement), shuffled."""
    i1, i0 = np.flatnonzero(y >= 0.5), np.flatnonzero(y < 0.5)
    k = min(len(i0), len(i1))
    keep = np.concatenate([rng.choice(i0, k, replace=False), rng.choice(i1, k, replace=False)])
    rng.shuffle(keep)
    return X[keep], y[keep]


def minmax(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The per-channel bounds of eq. 3.23."""
    return X.min(axis=0), X.max(axis=0)


# -- recording ------------------------------------------------------------------------------
def _trace_controller(cal, design: str, rows: list):
    class Recording(EcuController):
        """The ECU unchanged; what it saw and requested is written down each step."""

        def step(self, s):
            inp = sensors_to_inputs(s)
            out = self.em.step(inp, self.k * self.dt)
            rows.append((self.k * self.dt, inp.accel_pedal_pct, out.torque_demand_nm, inp.rear_speed_rpm,
                         inp.road_grade_pct, out.u_f > 0.0))
            self.k += 1
            return Commands(out.torque_cmd_front_nm, out.torque_cmd_rear_nm, out.front_clutch_close,
                            out.sync_request, out.u_f, out.torque_demand_nm)

    return lambda plant: Recording(EnergyManager(cal, design))


def record_trace(cycle: str, seed: int, options, params_path=None, ecu_path=None, map_path=None,
                 duration_s: float | None = None, design: str = SOURCE_DESIGN) -> Trace:
    """Drive ``cycle`` with the ECU's ``design`` (suboptimal: it requests every change) and keep its view."""
    cal = load_calibration(ecu_path, map_path)
    cyc = get_cycle(cycle)
    if duration_s is not None:
        cyc = cyc.truncated(duration_s)
    rows: list[tuple] = []
    run_offline(cyc, _trace_controller(cal, design, rows), load_params(params_path), options,
                driver=DriverParams(noise_seed=seed), record=False)
    a = np.array(rows, dtype=float)
    return Trace(cycle, seed, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5] > 0.5)
