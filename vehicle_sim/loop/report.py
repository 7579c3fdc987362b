"""The report of one run, as text or as one JSON object (``opener simulate``, ``opener run``, the plant process)."""

from __future__ import annotations

import json
import math
from typing import Any

from vehicle_sim.driving.cycles import Cycle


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


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(type(o))


def _clean(obj: Any) -> Any:
    """JSON has no NaN/inf: turn them into null rather than emit invalid JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def print_json(obj: Any) -> None:
    print(json.dumps(_clean(obj), default=_json_default, ensure_ascii=False))
