"""Full-throttle runs of the plant: top speed and acceleration times."""

from __future__ import annotations

from vehicle_sim.plant.model import DT, Plant, PlantInputs, PlantOptions
from vehicle_sim.plant.parameters import PlantParams


def full_throttle(params: PlantParams, seconds: float = 120.0, grade_pct: float = 0.0,
                  options: PlantOptions | None = None) -> tuple[list[float], list[float]]:
    """(t, v in km/h) of a standing start at 100 % accelerator, both motors at 50:50."""
    plant = Plant(params, options or PlantOptions(sync=False, hold_temperatures_c=60.0))
    s = plant.initial_state()
    ts, vs = [0.0], [0.0]
    w = plant.lon
    for _ in range(int(round(seconds / DT))):
        m_max = plant.motor.max_torque(s.v * w.ratio / w.r, s.v_dc, max(s.t_rot_f, s.t_rot_r))
        # Respect the pack's discharge limit as any controller would.
        wm = s.v * w.ratio / w.r
        lim = plant.battery.discharge_limit(s.soc)
        m = m_max if wm < 1.0 else min(m_max, 0.5 * 0.92 * lim / wm)
        s, _ = plant.step(s, PlantInputs(100.0, 0.0, m, m, True, False, grade_pct), DT)
        ts.append(s.t)
        vs.append(s.v * 3.6)
    return ts, vs


def top_speed_kmh(params: PlantParams, seconds: float = 150.0) -> float:
    _, v = full_throttle(params, seconds)
    return max(v)


def acceleration_time_s(params: PlantParams, v_from_kmh: float = 0.0, v_to_kmh: float = 100.0) -> float | None:
    t, v = full_throttle(params, 40.0)
    t0 = next((a for a, b in zip(t, v) if b >= v_from_kmh), None) if v_from_kmh > 0 else 0.0
    t1 = next((a for a, b in zip(t, v) if b >= v_to_kmh), None)
    if t0 is None or t1 is None:
        return None
    return t1 - t0
