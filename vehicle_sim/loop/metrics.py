"""The thesis's metrics of a run (§3.2.3) and the plant's energy account.

* ΔSOC (%) = SOC_initial - SOC_final
* ΔSOC_imp,BM5 (%) = (ΔSOC_BM5 - ΔSOC) / ΔSOC_BM5 x 100
* #switches: changes of the commanded u_f between consecutive steps; with the
  optimal design every change of the discretised u_f counts (thesis table 3.2)
* switches/s over the whole cycle duration (FTP-75 includes its soak, as the thesis's 2477 s do)
* min ΔT: shortest time between two consecutive switches
"""

from __future__ import annotations

from typing import Any

import numpy as np

J_PER_KWH = 3.6e6

# Below these a figure per distance or per time says more about the divisor than the drive (a run
# stopped at 11 s of NEDC's idle had 698 kWh/100 km over 0.00 km): it is not computed (None), and the
# reports say "too short to say". 0.1 km is about 10 s of urban driving; 1 s is 100 ticks.
MIN_DISTANCE_KM = 0.1
MIN_DURATION_S = 1.0


def switch_times(t: np.ndarray, u_f: np.ndarray) -> np.ndarray:
    """Times at which u_f changed (compared after rounding to the 0.001 grid)."""
    u = np.round(u_f, 3)
    idx = np.nonzero(u[1:] != u[:-1])[0] + 1
    return t[idx]


def switch_metrics(t: np.ndarray, u_f: np.ndarray, duration_s: float) -> dict[str, Any]:
    """#switches, switches/s (None under MIN_DURATION_S) and min ΔT (None under two switches)."""
    ts = switch_times(t, u_f)
    n = int(ts.size)
    return {
        "switches": n,
        "switches_per_s": n / duration_s if duration_s >= MIN_DURATION_S else None,
        "min_dt_s": round(float(np.min(np.diff(ts))), 6) if n >= 2 else None,
    }


def improvement_pct(dsoc: float, dsoc_ref: float) -> float:
    """ΔSOC_imp against a reference (BM5): positive = less charge used."""
    return (dsoc_ref - dsoc) / dsoc_ref * 100.0 if dsoc_ref else 0.0


def run_metrics(series: dict[str, np.ndarray], s0: Any, s1: Any, balance: dict[str, float],
                cycle: Any) -> dict[str, Any]:
    t = series["t"]
    dur = cycle.duration_s
    err = series["v_ref"] - series["v"]
    dist_km = s1.x / 1000.0
    e_term = (s1.e_batt_term - s0.e_batt_term) / J_PER_KWH
    m: dict[str, Any] = {
        "cycle": cycle.name,
        "duration_s": dur,
        "distance_km": dist_km,
        "dsoc_pct": (s0.soc - s1.soc) * 100.0,
        "soc_start_pct": s0.soc * 100.0,
        "soc_end_pct": s1.soc * 100.0,
        "energy_kwh": e_term,
        "kwh_per_100km": e_term / dist_km * 100.0 if dist_km >= MIN_DISTANCE_KM else None,
        "battery_chemical_kwh": balance["e_batt_chem"] / J_PER_KWH,
        "speed_rms_error_kmh": float(np.sqrt(np.mean(err * err)) * 3.6),
        "speed_max_error_kmh": float(np.max(np.abs(err)) * 3.6),
        "traction_wheel_kwh": balance["e_wheel_trac"] / J_PER_KWH,
        "recuperated_wheel_kwh": balance["e_wheel_regen"] / J_PER_KWH,
        "friction_brake_kwh": balance["e_brake"] / J_PER_KWH,
        "sync_kwh": balance["e_sync"] / J_PER_KWH,
        "syncs": s1.n_syncs - s0.n_syncs,
        "motor_losses_kwh": (balance["e_loss_front"] + balance["e_loss_rear"]) / J_PER_KWH,
        "gear_losses_kwh": balance["e_gear"] / J_PER_KWH,
        "battery_losses_kwh": balance["e_batt_loss"] / J_PER_KWH,
        "energy_balance_residual_pct": balance["residual"] / balance["e_batt_chem"] * 100.0 if balance["e_batt_chem"] else 0.0,
        # Same balance with the battery side taken from ΔSOC (∫ OCV dQ) instead of the power integral.
        "energy_balance_soc_residual_pct": balance["residual_soc"] / balance["e_batt_from_soc"] * 100.0 if balance["e_batt_from_soc"] else 0.0,
        "final_stator_c": [s1.t_stat_f, s1.t_stat_r],
        "battery_limit_violations": s1.n_discharge_violation + s1.n_charge_violation,
        "torque_commands_clamped": s1.n_torque_clamped - s0.n_torque_clamped,
    }
    m.update(switch_metrics(t, series["u_f"], dur))
    return m
