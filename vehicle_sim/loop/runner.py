"""Offline runner: drive a whole cycle in-process at the fixed step.

    result = run_offline(cycle, controller_factory, params, options)

The loop is the lock-step protocol of the CAN rig without the bus. At tick k:
the driver looks at the measured speed and sets the pedals; ESP-hev turns the
brake pedal into a recuperation request; the controller sees the pedals and
ESP request of tick k with every other signal as measured after tick k-1 (one
tick of latency, as over CAN) and commands torques and the clutch; the plant
steps once.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vehicle_sim.driving.course_driver import CourseDriver
from vehicle_sim.driving.courses import CourseRun
from vehicle_sim.driving.cycles import Cycle
from vehicle_sim.driving.driver import Driver, DriverParams, DriverVariation
from vehicle_sim.loop import metrics as metrics_mod
from vehicle_sim.plant.model import DT, Plant, PlantInputs, PlantOptions, PlantState, Sensors
from vehicle_sim.plant.parameters import PlantParams

COLUMNS = (
    "t", "v_ref", "v", "accel_pct", "brake_pct", "grade_pct", "u_f", "m_demand",
    "m_cmd_f", "m_cmd_r", "m_f", "m_r", "w_f", "w_r", "clutch", "soc", "v_dc", "i_batt",
    "p_el_f", "p_el_r", "t_stat_f", "t_rot_f", "t_stat_r", "t_rot_r", "t_cool",
    "friction_n", "regen_req_nm", "x",
)


# Rows are kept as Python tuples only a block at a time, then copied into one float64 array
# (a cycle's length is known; a course's is not, its blocks are joined at the end): a whole
# FTP-75's 247 401 rows of 28 floats as tuples held ~240 MB (the run's RSS was 443 MB).
BLOCK_ROWS = 4096
PROGRESS_TICKS = 50  # on_progress every 0.5 s of simulated time: ~100 calls a wall second at 50x real time


@dataclass
class RunResult:
    cycle: str
    controller: str
    options: PlantOptions
    series: dict[str, np.ndarray]
    metrics: dict[str, Any]
    balance: dict[str, float]
    final_state: PlantState
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def _initial_sensors(plant: Plant, s: PlantState) -> Sensors:
    """What the ECUs see before the first step: the car at rest."""
    mot = plant.motor
    bat = plant.battery
    return Sensors(
        t=0.0, v=s.v, accel_pedal_pct=0.0, brake_pedal_pct=0.0, grade_pct=0.0,
        w_front=s.w_front, w_rear=0.0, m_front=0.0, m_rear=0.0,
        t_stat_f=s.t_stat_f, t_rot_f=s.t_rot_f, t_stat_r=s.t_stat_r, t_rot_r=s.t_rot_r, t_cool=s.t_cool,
        i_dc_front=0.0, i_dc_rear=0.0, p_el_front=0.0, p_el_rear=0.0, v_dc=s.v_dc, i_batt=0.0,
        soc=s.soc, discharge_limit_w=bat.discharge_limit(s.soc), charge_limit_w=bat.charge_limit(s.soc),
        clutch=s.clutch, a_brake_req=0.0, regen_request_nm=0.0, friction_force_n=0.0,
        max_torque_front=mot.max_torque(0.0, s.v_dc, s.t_rot_f), max_torque_rear=mot.max_torque(0.0, s.v_dc, s.t_rot_r),
        ambient_c=plant.ambient,
    )


def run_offline(
    cycle: Cycle | CourseRun,
    make_controller: Callable[[Plant], Any],
    params: PlantParams,
    options: PlantOptions | None = None,
    dt: float = DT,
    driver: DriverParams | None = None,
    variation: DriverVariation | None = None,
    record: bool = True,
    stop=None,
    on_step=None,
    on_progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Drive ``cycle`` with the controller built by ``make_controller(plant)``: a time-based
    cycle, or a course (``CourseRun``) that its driver follows by position to its end.

    The controller has ``step(sensors) -> Commands``, a ``name`` and optionally
    ``close()`` (called at the end, also after an error). ``stop`` (a
    threading.Event) ends the run early: the result then covers the part
    driven. ``on_step(k, state)`` is called after every step; ``on_progress(t_sim_s)``
    every PROGRESS_TICKS steps (a progress bar: a call per half second of simulated time, not per step)."""
    plant = Plant(params, options)
    ctrl = make_controller(plant)
    course = isinstance(cycle, CourseRun)
    drv: CourseDriver | Driver
    if isinstance(cycle, CourseRun):
        drv = CourseDriver(params, cycle, dt, driver)
        n = drv.max_steps
    else:
        t_grid, v_ref, grade = cycle.resample(dt)
        drv = Driver(params, v_ref, grade, dt, driver, variation)
        n = len(t_grid)
    state0 = plant.initial_state()
    state = state0
    sens = _initial_sensors(plant, state)
    rows: list[tuple] = []
    blocks: list[np.ndarray] = []  # a course's
    table = None if course or not record else np.empty((n, len(COLUMNS)))
    filled = 0
    append = rows.append
    step = plant.step
    esp_request = plant.esp_request
    ctrl_step = ctrl.step
    drv_step = drv.step
    v_ref_at = drv.v_ref_at
    grade_at = drv.grade_at
    t0 = time.perf_counter()
    done = n
    try:
        for k in range(n):
            # a stop before the first step still drives that one step: a report covers at
            # least one tick (the metrics are reductions over the rows driven)
            if k and stop is not None and stop.is_set():
                done = k
                break
            accel, brake = drv_step(k, state.v, state.x)
            sens.accel_pedal_pct = accel
            sens.brake_pedal_pct = brake
            sens.a_brake_req, sens.regen_request_nm = esp_request(state, brake)
            cmd = ctrl_step(sens)
            g = grade_at(k)
            inputs = PlantInputs(accel, brake, cmd.torque_front_nm, cmd.torque_rear_nm,
                                 cmd.front_clutch_close, cmd.sync_request, g, 0.0)
            state, sens = step(state, inputs, dt)
            if record:
                append((
                    state.t, v_ref_at(k), state.v, accel, brake, g, cmd.u_f, cmd.torque_demand_nm,
                    cmd.torque_front_nm, cmd.torque_rear_nm, state.m_front, state.m_rear, state.w_front,
                    sens.w_rear, state.clutch, state.soc, state.v_dc, state.i_batt, sens.p_el_front,
                    sens.p_el_rear, state.t_stat_f, state.t_rot_f, state.t_stat_r, state.t_rot_r,
                    state.t_cool, sens.friction_force_n, sens.regen_request_nm, state.x,
                ))
                if len(rows) == BLOCK_ROWS:
                    if table is None:
                        blocks.append(np.array(rows, dtype=float))
                    else:
                        table[filled:filled + BLOCK_ROWS] = rows
                        filled += BLOCK_ROWS
                    rows.clear()
            if on_step is not None:
                on_step(k, state)
            if on_progress is not None and k % PROGRESS_TICKS == 0:
                on_progress(k * dt)
            if drv.done:  # a course driven to its end
                done = k + 1
                break
    finally:
        closer = getattr(ctrl, "close", None)
        if closer is not None:
            closer()
    wall = time.perf_counter() - t0
    series: dict[str, np.ndarray] = {}
    if record:
        if table is not None:
            if rows:
                table[filled:filled + len(rows)] = rows
            arr = table[:filled + len(rows)]  # a stopped run: the rows driven
        else:
            if rows or not blocks:
                blocks.append(np.array(rows, dtype=float).reshape(-1, len(COLUMNS)))
            arr = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
        del blocks, rows
        series = {name: arr[:, i] for i, name in enumerate(COLUMNS)}
    extra: dict[str, Any] = {}
    if isinstance(cycle, CourseRun) and isinstance(drv, CourseDriver):
        extra["course_completed"] = drv.done
        extra["start_delay_s"] = drv.plan.start_delay_s
        cycle = driven_cycle(cycle, series) if record and done else cycle.truncated(max(done, 1) * dt)
    elif done < n:
        cycle = cycle.truncated(max(done, 1) * dt)
    balance = plant.energy_balance(state0, state)
    m = metrics_mod.run_metrics(series, state0, state, balance, cycle) if record else {}
    m.update(extra)
    return RunResult(cycle.name, getattr(ctrl, "name", type(ctrl).__name__), plant.options, series, m,
                     balance, state, wall, extra)


def driven_cycle(run: CourseRun, series: dict[str, np.ndarray]) -> Cycle:
    """A course as it was driven: the driver's wanted speed over time (for the
    time-based metrics and reports)."""
    t = np.concatenate([[0.0], series["t"]])
    v = np.concatenate([[0.0], series["v_ref"]]) * 3.6
    g = np.concatenate([series["grade_pct"][:1], series["grade_pct"]])
    return Cycle(run.name, t, v, g, run.description, run.course.source,
                 notes=(f"driven by a course driver, seed {run.variation.seed}",))
