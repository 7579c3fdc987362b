"""`opener simulate`: one offline run, its report and its reference."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from vehicle_sim.driving.cycles import Cycle
from vehicle_sim.plant.parameters import PlantParams
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.bench.offline.policies import POLICIES
from vehicle_sim.loop.reference_controller import ReferenceController
from vehicle_sim.loop.runner import RunResult, run_offline

JSON_KEYS = (
    "cycle", "policy", "strategy", "duration_s", "distance_km", "dsoc_pct", "dsoc_imp_pct", "energy_kwh",
    "kwh_per_100km", "switches", "switches_per_s", "min_dt_s", "speed_rms_error_kmh",
    "speed_max_error_kmh", "friction_brake_kwh", "recuperated_wheel_kwh", "sync_kwh", "syncs",
    "energy_balance_residual_pct", "wall_s",
)


def policy_factory(name: str):
    cls = POLICIES[name]
    return lambda plant: ReferenceController(plant, cls(plant))


@dataclass
class SimulateOutcome:
    result: RunResult
    reference: RunResult | None
    report: dict[str, Any]


def simulate(cycle: Cycle, params: PlantParams, options: PlantOptions, make_controller, label: str,
             label_key: str = "policy", reference: bool = True, make_reference=None,
             driver=None) -> SimulateOutcome:
    """Run ``cycle`` with the controller, and BM5 (50:50) on the same set-up as reference
    (``make_reference``; the bench's fifty policy unless given)."""
    res = run_offline(cycle, make_controller, params, options, driver=driver)
    ref = None
    m = dict(res.metrics)
    if reference:
        if label in ("fifty", "BM5"):
            m["dsoc_imp_pct"] = 0.0
        else:
            ref = run_offline(cycle, make_reference or policy_factory("fifty"), params, options, driver=driver)
            m["dsoc_imp_pct"] = improvement_pct(m["dsoc_pct"], ref.metrics["dsoc_pct"])
            m["reference_dsoc_pct"] = ref.metrics["dsoc_pct"]
    m[label_key] = label
    m["wall_s"] = res.wall_s
    m["real_time_factor"] = m["duration_s"] / res.wall_s if res.wall_s > 0 else None
    m["plant"] = f"{params.meta.name} {params.meta.version}"
    m["sync"] = options.sync
    m["hold_temperatures_c"] = options.hold_temperatures_c
    return SimulateOutcome(res, ref, m)


def _fmt(x, spec: str, none: str = "-") -> str:
    return none if x is None else format(x, spec)


def format_report(m: dict[str, Any], cycle: Cycle, label_key: str = "policy") -> str:
    thermal = (f"temperatures held at {m['hold_temperatures_c']:g} °C" if m.get("hold_temperatures_c") is not None
               else "thermal plant running")
    # A course's duration is the run's own (the driver ends it); a cycle's is its trace's.
    dur = m.get("duration_s") or cycle.duration_s
    kind = "course" if m.get("course_completed") is not None else "cycle"
    lines = [
        f"{kind} {cycle.name} ({dur:.0f} s, {cycle.distance_km:.2f} km)"
        + (f", stand-in for {cycle.stand_in_for}" if cycle.stand_in_for else "")
        + f"; {label_key} {m[label_key]}",
        f"plant {m['plant']}; clutch synchronisation {'on' if m['sync'] else 'off (ideal clutch)'}; {thermal}",
        "",
        f"  ΔSOC                       {m['dsoc_pct']:.3f} %",
    ]
    if "dsoc_imp_pct" in m:
        lines.append(f"  ΔSOC_imp vs BM5 (50:50)    {m['dsoc_imp_pct']:.2f} %")
    lines += [
        f"  energy from battery        {m['energy_kwh']:.3f} kWh ({_fmt(m['kwh_per_100km'], '.1f')} kWh/100 km over {m['distance_km']:.2f} km)",
        f"  #switches                  {m['switches']} ({m['switches_per_s']:.3f} /s, min ΔT {_fmt(m['min_dt_s'], '.2f')} s)",
        f"  speed tracking             RMS {m['speed_rms_error_kmh']:.2f} km/h, max {m['speed_max_error_kmh']:.2f} km/h",
        f"  wheels                     traction {m['traction_wheel_kwh']:.3f} kWh, recuperated {m['recuperated_wheel_kwh']:.3f} kWh",
        f"  friction brakes            {m['friction_brake_kwh']:.3f} kWh",
        f"  synchronisation            {m['sync_kwh'] * 1000:.1f} Wh over {m['syncs']} syncs",
        f"  losses                     motors+inverters {m['motor_losses_kwh']:.3f} kWh, gears {m['gear_losses_kwh']:.3f} kWh, battery {m['battery_losses_kwh']:.3f} kWh",
        f"  energy balance residual    {m['energy_balance_residual_pct']:.1e} %",
        f"  wall time                  {m['wall_s']:.2f} s ({_fmt(m['real_time_factor'], '.0f')}x real time)",
    ]
    if m.get("battery_limit_violations"):
        lines.append(f"  WARNING: battery power limit exceeded in {m['battery_limit_violations']} steps")
    return "\n".join(lines)
