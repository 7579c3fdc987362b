"""The report of one run, as text or as one JSON object (``opener simulate``, ``opener run``, the plant process)."""

from __future__ import annotations

import json
import math
from typing import Any

from vehicle_sim.driving.cycles import Cycle
from vehicle_sim.loop.metrics import MIN_DISTANCE_KM, MIN_DURATION_S


def plural(n: int, word: str) -> str:
    """``n`` and ``word``, with an s where n is not 1: "1 sync", "3 syncs", "0 cycles"."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _fmt(x: float | None, spec: str, none: str = "-") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _imp(x: float | None) -> str:
    return _fmt(x, "+.2f")


def per_distance(m: dict[str, Any]) -> str:
    """kWh/100 km, or why not: a per-distance figure over a few metres is noise (metrics.MIN_DISTANCE_KM)."""
    if m.get("kwh_per_100km") is not None:
        return f"{m['kwh_per_100km']:.1f} kWh/100 km over {m['distance_km']:.2f} km"
    return f"kWh/100 km too short to say: {m['distance_km']:.2f} km driven, under {MIN_DISTANCE_KM:g} km"


def per_time(m: dict[str, Any], dur: float) -> str:
    """switches/s, or why not (metrics.MIN_DURATION_S)."""
    if m.get("switches_per_s") is not None:
        return f"{m['switches_per_s']:.3f} /s"
    return f"/s too short to say: {dur:.2f} s, under {MIN_DURATION_S:g} s"


def format_report(m: dict[str, Any], cycle: Cycle, label_key: str = "policy") -> str:
    """The human report. Keys beyond the metrics, where present: ``<label_key>_why`` (why this
    strategy: e.g. the calibration's default), ``reference`` / ``reference_dsoc_pct`` /
    ``reference_wall_s`` (the BM5 run), ``reference_why`` (why there is none), ``thesis`` (the
    thesis's own values, ``bench.offline.simulate.thesis_values``), ``wall_total_s``."""
    thermal = (f"temperatures held at {m['hold_temperatures_c']:g} °C" if m.get("hold_temperatures_c") is not None
               else "thermal plant running")
    # A course's duration is the run's own (the driver ends it); a cycle's is its trace's.
    dur = m.get("duration_s") or cycle.duration_s
    kind = "course" if m.get("course_completed") is not None else "cycle"
    why = m.get(f"{label_key}_why")
    lines = [
        f"{kind} {cycle.name} ({dur:.0f} s, {cycle.distance_km:.2f} km)"
        + (f", stand-in for {cycle.stand_in_for}" if cycle.stand_in_for else "")
        + f"; {label_key} {m[label_key]}" + (f" ({why})" if why else ""),
        f"plant {m['plant']}; clutch synchronisation {'on' if m['sync'] else 'off (ideal clutch)'}; {thermal}",
        "",
    ]
    if m.get("soc_start_pct") is not None:
        lines.append(f"  SOC                        {m['soc_start_pct']:.2f} % at the start, {m['soc_end_pct']:.2f} % at the end")
    lines.append(f"  ΔSOC                       {m['dsoc_pct']:.3f} % (SOC points used: start - end)")
    ref_name = m.get("reference", "BM5")
    if "dsoc_imp_pct" in m:
        ref = (f"BM5's ΔSOC {m['reference_dsoc_pct']:.3f} %" if m.get("reference_dsoc_pct") is not None
               else f"{m[label_key]} is the reference itself")
        lines.append(f"  ΔSOC_imp vs {ref_name} (50:50)    {_imp(m['dsoc_imp_pct'])} % "
                     f"(relative: (ΔSOC_BM5 - ΔSOC) / ΔSOC_BM5, thesis §3.2.3; {ref})")
    elif m.get("reference_why"):
        lines.append(f"  ΔSOC_imp vs BM5 (50:50)    - ({m['reference_why']})")
    th = m.get("thesis")
    if th:
        table, _, model = th["source"].partition(", ")
        given = [(k, f) for k, f in (("dsoc_pct", "ΔSOC {:.3f} %"), ("dsoc_imp_pct", "ΔSOC_imp {:+.2f} %"),
                                     ("switches", "#switches {:.0f}"), ("min_dt_s", "min ΔT {:g} s"))
                 if th.get(k) is not None]  # the §3.3.3 tables give some of them only
        lines.append(f"  thesis, {table}".ljust(29) + ", ".join(f.format(th[k]) for k, f in given)
                     + f" ({th['thesis_cycle']}, {model})")
    min_dt = (f"min ΔT {m['min_dt_s']:.2f} s" if m.get("min_dt_s") is not None
              else "no min ΔT: fewer than two switches")
    lines += [
        f"  energy from battery        {m['energy_kwh']:.3f} kWh ({per_distance(m)})",
        f"  #switches                  {m['switches']} ({per_time(m, dur)}, {min_dt})",
        f"  speed tracking             RMS {m['speed_rms_error_kmh']:.2f} km/h, max {m['speed_max_error_kmh']:.2f} km/h",
        f"  wheels                     traction {m['traction_wheel_kwh']:.3f} kWh, recuperated {m['recuperated_wheel_kwh']:.3f} kWh",
        f"  friction brakes            {m['friction_brake_kwh']:.3f} kWh",
        f"  synchronisation            {m['sync_kwh'] * 1000:.1f} Wh over {plural(m['syncs'], 'sync')}",
        f"  losses                     motors+inverters {m['motor_losses_kwh']:.3f} kWh, gears {m['gear_losses_kwh']:.3f} kWh, battery {m['battery_losses_kwh']:.3f} kWh",
        f"  energy balance residual    {m['energy_balance_residual_pct']:.1e} %",
    ]
    run_wall = (f"the run {m['wall_s']:.2f} s = {_fmt(m.get('real_time_factor'), '.0f')}x real time "
                f"({dur:.0f} s simulated)")
    if m.get("wall_total_s") is not None:
        parts = [run_wall]
        if m.get("reference_waited_s") is not None:  # opener run: beside the rig, in a process of its own
            parts.append(f"the {ref_name} reference {m['reference_wall_s']:.2f} s beside it "
                         f"(waited for {m['reference_waited_s']:.2f} s after the rig)")
        elif m.get("reference_wall_s") is not None:
            parts.append(f"the {ref_name} reference {m['reference_wall_s']:.2f} s")
        lines.append(f"  wall time                  {m['wall_total_s']:.2f} s in all: " + ", ".join(parts))
    else:
        lines.append(f"  wall time                  {run_wall}")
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
