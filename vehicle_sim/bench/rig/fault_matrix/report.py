"""The fault matrix's report: the table of outcomes and an outcome as JSON.

``format_matrix`` writes the table docs/fault_matrix.md holds, ``outcome_dict``
an outcome for ``scripts/fault_matrix.py --json``. Its own module: it words
what ``judge`` found and judges nothing itself.
"""

from __future__ import annotations

from typing import Any

from firmware_py.core.signals import EcuMode
from vehicle_sim.bench.rig.fault_matrix.judge import Outcome
from vehicle_sim.bench.rig.fault_matrix.scenarios import MODE_NAMES


def _ticks(n: int | None) -> str:
    return "-" if n is None else f"+{n}"


def reaction_text(o: Outcome) -> str:
    parts = []
    if o.degraded_at is not None and o.worst_mode >= EcuMode.DEGRADED:
        parts.append(f"degraded {_ticks(o.degraded_at)}")
    if o.safe_mode_at is not None:
        parts.append(f"safe stop {_ticks(o.safe_mode_at)}")
    if o.recovered_at is not None:
        parts.append(f"normal {_ticks(o.recovered_at)} after")
    for side, t in sorted(o.stator_flagged_at_s.items()):
        parts.append(f"{side} stator flagged +{t:.2f} s")
    if o.plant_timeouts:
        parts.append(f"plant traction off x{o.plant_timeouts}")
    if o.report.get("torque_commands_clamped"):
        parts.append(f"plant clamped {o.report['torque_commands_clamped']} ticks")
    n = o.report.get("ecu_send_retries", 0) + o.report.get("send_retries", 0)
    if n:
        parts.append(f"{n} send retries")
    if o.report.get("ecu_foreign_frames"):
        parts.append(f"ECU foreign {o.report['ecu_foreign_frames']}")
    if o.attack:
        n = sum(int(a.get("injected") or 0) for a in o.attack.get("attacks", []))
        parts.append(f"{n} frames injected")
    if o.torque_deviation_nm is not None:
        parts.append(f"rear torque {o.torque_deviation_nm:.2f} Nm off the attack-free run at most")
    if o.overruns_in_fault is not None and o.report.get("ecu_lateness_p99_us") is not None:
        parts.append(f"ECU overruns {o.overruns_in_fault} during it, lateness p99 {o.report['ecu_lateness_p99_us']:.0f} us")
    return ", ".join(parts) or "none"


def safe_text(o: Outcome) -> str:
    out = []
    if o.torque_zero_at is not None:
        out.append(f"ECU {o.torque_zero_at}")
    if o.plant_safe_at is not None:
        out.append(f"plant {o.plant_safe_at}")
    return ", ".join(out) or "-"


def run_text(o: Outcome) -> str:
    if o.completed:
        return "completed"
    return f"stopped: {o.stop_reason}" if o.stop_reason else "stopped"


def format_matrix(outcomes: list[Outcome]) -> str:
    rows = [("scenario", "reaction", "safe state (ticks)", "rejected", "run", "check")]
    for o in outcomes:
        rej = ", ".join(f"{k} {v}" for k, v in sorted(o.rejected.items())) or "0"
        failed = [w for w, ok, _ in o.checks if not ok]
        rows.append((o.scenario.name, reaction_text(o), safe_text(o), rej, run_text(o),
                     "ok" if not failed else "FAIL: " + "; ".join(failed)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for j, r in enumerate(rows):
        cells = [r[i][:widths[i]].ljust(widths[i]) for i in range(len(r))]
        lines.append("| " + " | ".join(cells) + " |")
        if j == 0:
            lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def outcome_dict(o: Outcome) -> dict[str, Any]:
    return {"scenario": o.scenario.name, "faults": list(o.scenario.faults), "mode": o.scenario.mode,
            "expected": o.scenario.reaction, "reaction": reaction_text(o), "worst_mode": MODE_NAMES.get(o.worst_mode),
            "degraded_at_ticks": o.degraded_at, "safe_stop_at_ticks": o.safe_mode_at,
            "torque_zero_at_ticks": o.torque_zero_at, "plant_safe_at_ticks": o.plant_safe_at,
            "recovered_after_ticks": o.recovered_at, "overruns_in_fault": o.overruns_in_fault,
            "two_process": o.two_process, "stator_flagged_at_s": o.stator_flagged_at_s,
            "rejected": o.rejected, "torque_excess_nm": o.torque_excess_nm, "completed": o.completed,
            "attack": o.attack, "node_rejected": o.node_rejected, "torque_deviation_nm": o.torque_deviation_nm,
            "baseline_log": o.baseline_log, "dbc": o.dbc,
            "stop_reason": o.stop_reason, "passed": o.passed,
            "checks": [{"what": w, "ok": ok, "detail": d} for w, ok, d in o.checks], "wall_s": o.wall_s,
            "ecu_lateness_p99_us": o.report.get("ecu_lateness_p99_us"), "ecu_overruns": o.report.get("ecu_overruns"),
            "log": o.log}
