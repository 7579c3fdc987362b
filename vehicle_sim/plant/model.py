"""The plant: one step of the whole vehicle at the fixed 10 ms step.

    plant = Plant(params, PlantOptions(...))
    state = plant.initial_state()
    state, sensors = plant.step(state, inputs, dt)

``step`` is a function of (state, inputs, dt) only: it reads no clock and keeps
nothing between calls, so runs are reproducible and any state can be saved,
copied and resumed.

Order within a step (zero-order hold on every input; each phase uses only the
inputs, the state at the start of the step and what earlier phases produced):
 1. the front clutch moves through open -> synchronising -> engaging -> closed
    (and closed -> disengaging -> open) on the speeds at the start of the step
    (``clutch.transition``); it decides whether the front motor may take
    torque and whether its rotor turns with the axle during the step;
 2. each axle's torque follows its command through a first-order lag, inside
    the envelope; the front axle gets torque only with its dog clutch closed;
 3. ESP-hev turns the brake pedal into a requested deceleration and a
    recuperation request (from the motors' envelope and the battery limit);
    the friction brakes make up the requested deceleration from the *actual*
    motor torque; the vehicle speed integrates eq. 2.1 with the rotating
    inertias;
 4. each motor's losses and electrical power over the step; a decoupled front
    motor spins down by its own drag, and synchronising it to the axle costs
    battery energy (rotor inertia + losses) (``clutch.free_rotor``);
 5. the battery delivers the inverters' power: current, V_DC sag, SOC;
 6. the thermal plant takes every loss as heat;
 7. the energy accumulators are summed into the new state;
 8. the sensors read the new state.

Energy bookkeeping: forces are constant over a step, so every work term is
force x mean speed x dt and the kinetic-energy change equals the net work
exactly. The balance battery = road loads + friction + losses + ΔKE therefore
closes to rounding error; a drift in it means a bookkeeping bug.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from dbc.common.tomlfile import load_toml
from dbc.common.units import TICK_S
from vehicle_sim.plant.battery import Battery
from vehicle_sim.plant.clutch import Clutch as Clutch  # re-exported (explicitly, for mypy): callers import it from here
from vehicle_sim.plant.clutch import free_rotor, transition
from vehicle_sim.plant.esp_hev import EspHev
from vehicle_sim.plant.longitudinal import Longitudinal
from vehicle_sim.plant.parameters import ParameterError, PlantParams
from vehicle_sim.plant.pmsm import PMSM
from vehicle_sim.plant.thermal import ThermalPlant

DT = TICK_S  # s, the fixed step of the rig (dbc.common.units)


# The state holds the clutch as a plain int; a module global is far cheaper to
# reach than an enum member, and the step compares it every 10 ms.
_CLOSED = int(Clutch.CLOSED)
Heat = tuple[float, float, float, float]  # (copper, iron, mechanical, inverter) W of a motor
_NO_HEAT = (0.0, 0.0, 0.0, 0.0)  # (copper, iron, mechanical, inverter) W of a motor that is off


@dataclass(frozen=True)
class PlantOptions:
    """How the plant is run (not what it is: that is the parameter file).

    The defaults are the physical set-up. Each switch below turns one physical
    effect into the assumption the thesis states for its simulations
    (``thesis_options``, docs/thesis_setup.md):

    sync: model the front dog clutch's speed synchronisation and spin-down
        (thesis §3.3.3). Off gives the ideal clutch of thesis §3.2: the front
        motor couples and decouples instantly and costs nothing while open.
    hold_temperatures_c: keep every motor temperature fixed at this value
        (thesis ch. 3 runs all strategies at 60 °C, fig. 3.1); None runs the thermal plant.
    idle_losses: a coupled motor given no torque still pays its iron, friction and
        inverter standby losses. Off is eq. 3.4 of the thesis: a motor's draw is its
        share of the demand over its efficiency, so a motor given no torque draws
        nothing (its appendix B has front only = rear only within 0.02 points).
    current_limit: the inverter's phase-current limit caps the torque of a hot
        magnet and in field weakening. Off leaves the envelope of fig. 2.5 alone.
    auxiliaries: the parameter file's auxiliary load is drawn. Off draws none
        (thesis §4.5.2, p. 80: "no auxiliaries, only traction is taken into account").
    setup: the name of the set-up these options came from, for reports only.
    """

    sync: bool = True
    hold_temperatures_c: float | None = None
    initial_soc: float | None = None
    ambient_c: float | None = None
    initial_temperatures_c: tuple[float, float, float, float, float] | None = None  # Tf_stat, Tr_stat, T_cool, Tf_rot, Tr_rot
    both_motors_recuperate: bool | None = None
    idle_losses: bool = True
    current_limit: bool = True
    auxiliaries: bool = True
    setup: str = "physical"


SETUPS = ("physical", "thesis")
THESIS_SETUP_FILE = Path(__file__).resolve().parents[1] / "params" / "thesis_setup.toml"
THESIS_SWITCHES = ("sync", "hold_temperatures_c", "idle_losses", "current_limit", "auxiliaries")


@functools.lru_cache(maxsize=1)
def thesis_switches() -> dict[str, bool | float]:
    """The thesis set-up's switches, from vehicle_sim/params/thesis_setup.toml (each cited there)."""
    table = load_toml(THESIS_SETUP_FILE, "set-up file", ParameterError)["setup"]
    return {k: table[k] for k in THESIS_SWITCHES}


# Below this a motor counts as given no torque: the torque lag (20 ms) never decays to exactly
# zero, and the same 0.5 Nm is where the ideal clutch already lets the front decouple.
NO_TORQUE_NM = 0.5


def thesis_options(sync: bool | None = None, **overrides: Any) -> PlantOptions:
    """The thesis's set-up: the plant under the assumptions its simulations state.

    ``sync`` None or False is §3.2's ideal clutch (appendix B); ``sync=True`` is §3.3.3's
    model with the ~500 ms synchronisation (tables 3.6-3.8). ``overrides`` switch one
    physical effect back on for a controlled experiment (``idle_losses=True``, ...)."""
    base: dict[str, Any] = {**thesis_switches(), "setup": "thesis"}
    if sync is not None:
        base["sync"] = sync
    base.update(overrides)
    return PlantOptions(**base)


@dataclass(slots=True)
class PlantInputs:
    """Everything that acts on the plant during one step."""

    accel_pedal_pct: float = 0.0
    brake_pedal_pct: float = 0.0
    torque_cmd_front_nm: float = 0.0
    torque_cmd_rear_nm: float = 0.0
    front_clutch_close: bool = True
    sync_request: bool = False
    grade_pct: float = 0.0
    wind_ms: float = 0.0


@dataclass(slots=True)
class PlantState:
    t: float
    v: float                # vehicle speed, m/s
    x: float                # distance, m
    soc: float
    v_dc: float
    i_batt: float
    m_front: float          # actual axle torque of the front motor (Nm, at the shaft)
    m_rear: float
    w_front: float          # front motor speed, rad/s (its own when decoupled)
    clutch: int
    clutch_timer: float
    t_stat_f: float
    t_rot_f: float
    t_stat_r: float
    t_rot_r: float
    t_cool: float
    # Energy accumulators, J.
    e_batt_chem: float = 0.0     # ∫ OCV I dt
    e_batt_term: float = 0.0     # ∫ V_DC I dt (what the inverters drew)
    e_batt_loss: float = 0.0     # ∫ R I² dt
    e_loss_front: float = 0.0    # motor + inverter losses, front (incl. during sync)
    e_loss_rear: float = 0.0
    e_gear: float = 0.0
    e_aero: float = 0.0
    e_roll: float = 0.0
    e_grade: float = 0.0
    e_brake: float = 0.0         # friction brakes
    e_spin: float = 0.0          # kinetic energy a decoupled front rotor lost to its drag
    e_sync: float = 0.0          # battery energy drawn by the front motor while synchronising/engaging
    e_aux: float = 0.0
    e_wheel_trac: float = 0.0    # motor work delivered to the wheels (traction)
    e_wheel_regen: float = 0.0   # wheel work taken back by the motors (recuperation, > 0)
    # Diagnostics.
    n_discharge_violation: int = 0
    n_charge_violation: int = 0
    n_battery_saturated: int = 0
    n_syncs: int = 0
    n_torque_clamped: int = 0     # steps with a torque command beyond the envelope (the inverter clamps it)


@dataclass(slots=True)
class Sensors:
    """What the vehicle's ECUs measure and put on the bus after a step."""

    t: float
    v: float
    accel_pedal_pct: float
    brake_pedal_pct: float
    grade_pct: float
    w_front: float
    w_rear: float
    m_front: float
    m_rear: float
    t_stat_f: float
    t_rot_f: float
    t_stat_r: float
    t_rot_r: float
    t_cool: float
    i_dc_front: float
    i_dc_rear: float
    p_el_front: float
    p_el_rear: float
    v_dc: float
    i_batt: float
    soc: float
    discharge_limit_w: float
    charge_limit_w: float
    clutch: int
    a_brake_req: float           # requested brake deceleration, m/s²
    regen_request_nm: float      # ESP-hev: motor torque recuperation may apply (<= 0)
    friction_force_n: float
    max_torque_front: float
    max_torque_rear: float
    ambient_c: float = 25.0


STATE_FIELDS = tuple(f.name for f in fields(PlantState))


class Plant:
    def __init__(self, params: PlantParams, options: PlantOptions | None = None) -> None:
        self.params = params
        self.options = options or PlantOptions()
        o = self.options
        self.motor = PMSM(params.pmsm, current_limit=o.current_limit)  # both motors are identical (thesis ch. 2)
        self.battery = Battery(params.battery)
        if not o.auxiliaries:
            self.battery.aux_w = 0.0
        self.esp = EspHev(params.esp_hev)
        self.lon = Longitudinal(params.vehicle, params.driveline, params.pmsm)
        self.thermal = ThermalPlant(params.thermal)
        self.clutch_params = params.clutch
        self.tau = params.driveline.torque_time_constant_s
        self.j_front = self.lon.j_motor_side
        self.ambient = params.thermal.ambient_c if o.ambient_c is None else o.ambient_c
        self.both_regen = params.esp_hev.both_motors_recuperate if o.both_motors_recuperate is None else o.both_motors_recuperate
        # Worked out once instead of every 10 ms. Each is the very expression the
        # step needs, so no figure depends on whether it is cached.
        self._sync = o.sync
        self._hold = o.hold_temperatures_c is not None
        self._idle = o.idle_losses
        self._rotor_share = params.pmsm.iron_loss_rotor_share
        self._alpha = self._lag(DT)
        # ESP-hev's answer for the last state and brake pedal asked (esp_request): the step for
        # the same state and pedal takes it instead of working it out a second time.
        self._esp_at: tuple[PlantState | None, float, float, float, float, float, float, int] = (
            None, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
        self._m_eq_coupled = self.lon.equivalent_mass(True)
        self._m_eq_free = self.lon.equivalent_mass(False)

    # -- state ----------------------------------------------------------------
    def initial_state(self) -> PlantState:
        o, th = self.options, self.params.thermal
        soc = self.params.battery.initial_soc if o.initial_soc is None else o.initial_soc
        if o.hold_temperatures_c is not None:
            h = o.hold_temperatures_c
            tsf = tsr = trf = trr = tc = h
        elif o.initial_temperatures_c is not None:
            tsf, tsr, tc, trf, trr = o.initial_temperatures_c
        else:
            tsf = tsr = th.initial_stator_c
            trf = trr = th.initial_rotor_c
            tc = th.initial_coolant_c
        ocv = self.battery.ocv(soc)
        return PlantState(
            t=0.0, v=0.0, x=0.0, soc=soc, v_dc=ocv, i_batt=0.0, m_front=0.0, m_rear=0.0,
            w_front=0.0, clutch=int(Clutch.CLOSED), clutch_timer=0.0,
            t_stat_f=tsf, t_rot_f=trf, t_stat_r=tsr, t_rot_r=trr, t_cool=tc,
        )

    def front_coupled(self, clutch: int) -> bool:
        """Whether the front rotor turns with the axle (and is part of m_eq)."""
        return (not self.options.sync) or clutch == Clutch.CLOSED or clutch == Clutch.DISENGAGING

    def kinetic_energy(self, s: PlantState) -> float:
        ke = 0.5 * self.lon.equivalent_mass(self.front_coupled(s.clutch)) * s.v * s.v
        if not self.front_coupled(s.clutch):
            ke += 0.5 * self.j_front * s.w_front * s.w_front
        return ke

    def esp_request(self, s: PlantState, brake_pedal_pct: float) -> tuple[float, float]:
        """ESP-hev for the current state: (requested brake deceleration m/s²,
        total motor torque recuperation may apply, Nm <= 0)."""
        a_req = self.esp.requested_decel(brake_pedal_pct)
        if a_req <= 0.0:
            regen = 0.0
        else:
            lon = self.lon
            w_r = s.v * lon.ratio / lon.r
            regen = self._regen_request(s, a_req, w_r, self.motor.max_torque(w_r, s.v_dc, s.t_rot_r))
        self._esp_at = (s, brake_pedal_pct, a_req, regen, s.v, s.v_dc, s.soc, s.clutch)
        return a_req, regen

    def _regen_request(self, s: PlantState, a_req: float, w_r: float, gen_lim: float) -> float:
        """ESP-hev's recuperation request for a_req > 0; gen_lim is one motor's
        envelope at the rear axle's speed w_r and the state's V_DC."""
        if self.both_regen and (s.clutch == _CLOSED or not self._sync):
            gen_lim *= 2.0
        lon = self.lon
        chg = self.battery.charge_limit(s.soc)
        return self.esp.regen_request(a_req, s.v, lon.mass, lon.r, lon.ratio, lon.eta, w_r, gen_lim, chg)

    def _lag(self, dt: float) -> float:
        """Share of the way to its command an axle torque covers in dt."""
        return 1.0 - math.exp(-dt / self.tau) if self.tau > 0 else 1.0

    # -- the step ---------------------------------------------------------------
    def step(self, s: PlantState, u: PlantInputs, dt: float = DT) -> tuple[PlantState, Sensors]:
        """The plant over dt under inputs u (held over the step): (next state, sensors).

        The phases, in the order they run (see the module docstring for the physics):
         1. ``clutch.transition``: the front clutch's new state, whether front
            torque may pass, whether the rotor turns with the axle;
         2. ``_actuate``: envelope and the axle torques' lag;
         3. ``_brakes_and_speed``: ESP-hev, friction brakes, road loads, eq. 2.1;
         4. ``_losses``: losses and electrical power of both motors, the
            decoupled front rotor by ``clutch.free_rotor``;
         5. ``_battery``: current, V_DC, SOC, limit violations;
         6. ``_thermal``: temperatures, or held;
         7. energy accumulators and the new state, here;
         8. ``_sensors``: what the ECUs measure.
        """
        lon = self.lon
        v0 = s.v
        w_r0 = v0 * lon.ratio / lon.r
        clutch = s.clutch
        new_clutch, timer, torque_ok, coupled, sync_started = transition(
            clutch, s.clutch_timer, u.front_clutch_close, u.sync_request, w_r0, s.w_front,
            self.clutch_params, self._sync, dt,
        )
        m_f, m_r, m_max_r, clamped, energised = self._actuate(s, u, w_r0, torque_ok, coupled, new_clutch, dt)
        a_req, regen_req, v1, friction, f_aero, f_roll, f_grade, f_wheel_f, f_wheel_r = self._brakes_and_speed(
            s, u, m_f, m_r, w_r0, m_max_r, coupled, dt,
        )
        v_avg = 0.5 * (v0 + v1)
        w_avg = v_avg * lon.ratio / lon.r
        w_r1 = v1 * lon.ratio / lon.r
        w_f1, p_el_f, p_el_r, loss_f, loss_r, heat_f, heat_r, e_spin, e_sync = self._losses(
            s, m_f, m_r, w_avg, w_r1, clutch, new_clutch, coupled, energised, dt,
        )
        ocv, i_b, v_dc1, soc1, n_sat, n_dis, n_chg = self._battery(s, p_el_f, p_el_r, dt)
        tsf, trf, tsr, trr, tc = self._thermal(s, heat_f, heat_r, dt)

        # Energy accumulators: each work term is force x mean speed x dt.
        dx = v_avg * dt
        w_wheel_f = f_wheel_f * dx if coupled else 0.0
        w_wheel_r = f_wheel_r * dx
        p_mot_f = m_f * w_avg if coupled else 0.0
        trac = (w_wheel_f if w_wheel_f > 0 else 0.0) + (w_wheel_r if w_wheel_r > 0 else 0.0)
        regen = (-w_wheel_f if w_wheel_f < 0 else 0.0) + (-w_wheel_r if w_wheel_r < 0 else 0.0)
        bat = self.battery
        ns = PlantState(
            t=s.t + dt, v=v1, x=s.x + dx, soc=soc1, v_dc=v_dc1, i_batt=i_b,
            m_front=m_f, m_rear=m_r, w_front=w_f1, clutch=new_clutch, clutch_timer=timer,
            t_stat_f=tsf, t_rot_f=trf, t_stat_r=tsr, t_rot_r=trr, t_cool=tc,
            e_batt_chem=s.e_batt_chem + ocv * i_b * dt,
            e_batt_term=s.e_batt_term + v_dc1 * i_b * dt,
            e_batt_loss=s.e_batt_loss + bat.r * i_b * i_b * dt,
            e_loss_front=s.e_loss_front + loss_f * dt,
            e_loss_rear=s.e_loss_rear + loss_r * dt,
            e_gear=s.e_gear + (p_mot_f + m_r * w_avg) * dt - (w_wheel_f + w_wheel_r),
            e_aero=s.e_aero + f_aero * dx,
            e_roll=s.e_roll + f_roll * dx,
            e_grade=s.e_grade + f_grade * dx,
            e_brake=s.e_brake + friction * dx,
            e_spin=e_spin, e_sync=e_sync,
            e_aux=s.e_aux + bat.aux_w * dt,
            e_wheel_trac=s.e_wheel_trac + trac,
            e_wheel_regen=s.e_wheel_regen + regen,
            n_discharge_violation=n_dis, n_charge_violation=n_chg,
            n_battery_saturated=n_sat, n_syncs=s.n_syncs + 1 if sync_started else s.n_syncs,
            n_torque_clamped=s.n_torque_clamped + (1 if clamped else 0),
        )
        return ns, self._sensors(ns, u, w_r1, p_el_f, p_el_r, a_req, regen_req, friction)

    def _actuate(
        self, s: PlantState, u: PlantInputs, w_r0: float, torque_ok: bool, coupled: bool, new_clutch: int, dt: float,
    ) -> tuple[float, float, float, bool, bool]:
        """Axle torques at the end of the step: each follows its command through
        the inverter's first-order lag, the command clamped to the envelope at the
        start of the step. -> (m_front, m_rear, rear envelope, clamped, front energised)."""
        mot = self.motor
        v_dc = s.v_dc
        m_max_r = mot.max_torque(w_r0, v_dc, s.t_rot_r)
        w_f0 = s.w_front if self._sync else w_r0
        # A rotor at the axle's speed and the rear's magnet temperature has the rear's limit:
        # no need to work it out twice.
        m_max_f = m_max_r if w_f0 == w_r0 and s.t_rot_f == s.t_rot_r else mot.max_torque(w_f0, v_dc, s.t_rot_f)
        alpha = self._alpha if dt == DT else self._lag(dt)
        cmd_r = u.torque_cmd_rear_nm
        if cmd_r != cmd_r:  # NaN: the inverter ignores an unusable command
            cmd_r = 0.0
        clamped = cmd_r > m_max_r + 0.5 or cmd_r < -m_max_r - 0.5
        cmd_r = m_max_r if cmd_r > m_max_r else (-m_max_r if cmd_r < -m_max_r else cmd_r)
        m_r = s.m_rear + (cmd_r - s.m_rear) * alpha
        cmd_f = u.torque_cmd_front_nm if torque_ok else 0.0
        if cmd_f != cmd_f:
            cmd_f = 0.0
        clamped = clamped or cmd_f > m_max_f + 0.5 or cmd_f < -m_max_f - 0.5
        cmd_f = m_max_f if cmd_f > m_max_f else (-m_max_f if cmd_f < -m_max_f else cmd_f)
        m_f = s.m_front + (cmd_f - s.m_front) * alpha
        if self._sync:
            # Torque reaches the axle only while the teeth are in.
            energised = coupled
            if not coupled:
                m_f = 0.0
        else:
            # Ideal clutch: the front decouples as soon as its torque has decayed
            # (same lag as any torque change, so no torque hole at a switch).
            energised = new_clutch == _CLOSED or abs(m_f) > 0.5
            if not energised:
                m_f = 0.0
        return m_f, m_r, m_max_r, clamped, energised

    def _brakes_and_speed(
        self, s: PlantState, u: PlantInputs, m_f: float, m_r: float, w_r0: float, m_max_r: float,
        coupled: bool, dt: float,
    ) -> tuple[float, float, float, float, float, float, float, float, float]:
        """ESP-hev, friction brakes, road loads and eq. 2.1 over the step.
        -> (a_brake_req, regen_request, v at the end, friction, aero, rolling,
        grade force, front and rear wheel force), forces in N."""
        lon = self.lon
        v0 = s.v
        at = self._esp_at
        if (at[0] is s and at[1] == u.brake_pedal_pct and at[4] == v0 and at[5] == s.v_dc and at[6] == s.soc
                and at[7] == s.clutch):
            a_req, regen_req = at[2], at[3]  # what esp_request found for this state: the same sums
        else:
            a_req = self.esp.requested_decel(u.brake_pedal_pct)
            # ESP-hev's generator limit is the rear envelope the actuation just used.
            regen_req = 0.0 if a_req <= 0.0 else self._regen_request(s, a_req, w_r0, m_max_r)
        # Friction brakes make up the requested deceleration from the motors'
        # actual torque (they cannot push).
        f_wheel_f = lon.wheel_force(m_f)
        f_wheel_r = lon.wheel_force(m_r)
        f_motor = f_wheel_r + f_wheel_f
        f_brake_req = lon.mass * a_req
        friction = f_brake_req + f_motor if f_brake_req > 0.0 else 0.0
        if friction < 0.0:
            friction = 0.0
        f_roll, f_grade = lon.grade_forces(u.grade_pct)
        f_aero = lon.aero(v0, u.wind_ms)
        if v0 <= 0.0:
            f_roll = 0.0  # static at standstill: the stop clamp below holds the car

        # Vehicle speed (eq. 2.1).
        m_eq = self._m_eq_coupled if coupled else self._m_eq_free
        f_net = f_motor - friction - f_aero - f_roll - f_grade
        v1 = v0 + f_net / m_eq * dt
        if v1 < 0.0:
            # The car stops within the step instead of rolling back: the brakes
            # (or the hill hold) take exactly the force that ends it at rest.
            v1 = 0.0
            friction = f_motor - f_aero - f_roll - f_grade + m_eq * v0 / dt
            if friction < 0.0:
                # No brake needed to stop: the tyres' static resistance holds the car.
                f_roll += friction
                friction = 0.0
        return a_req, regen_req, v1, friction, f_aero, f_roll, f_grade, f_wheel_f, f_wheel_r

    def _losses(
        self, s: PlantState, m_f: float, m_r: float, w_avg: float, w_r1: float,
        clutch: int, new_clutch: int, coupled: bool, energised: bool, dt: float,
    ) -> tuple[float, float, float, float, float, Heat, Heat, float, float]:
        """Losses and electrical power of both motors over the step, at the
        temperatures and V_DC of its start. -> (front rotor speed at the end,
        p_el front, p_el rear, loss front, loss rear, heat front, heat rear,
        e_spin, e_sync); heats as (copper, iron, mechanical, inverter) in W."""
        mot = self.motor
        v_dc = s.v_dc
        idle = self._idle
        if (w_avg > 0.05 or m_r != 0.0) and (idle or not -NO_TORQUE_NM < m_r < NO_TORQUE_NM):
            heat_r = mot.losses(m_r, w_avg, s.t_stat_r, s.t_rot_r, v_dc)
        else:
            heat_r = _NO_HEAT  # inverter in standby at standstill (and, eq. 3.4, a motor given no torque)
        loss_r = heat_r[0] + heat_r[1] + heat_r[2] + heat_r[3]
        p_el_r = m_r * w_avg + loss_r
        if not coupled:
            w_f1, p_el_f, loss_f, heat_f, e_spin, e_sync = free_rotor(
                clutch, new_clutch, s.w_front, w_r1, s.t_stat_f, s.t_rot_f, v_dc,
                mot, self.j_front, self.clutch_params, dt, s.e_spin, s.e_sync,
            )
            return w_f1, p_el_f, p_el_r, loss_f, loss_r, heat_f, heat_r, e_spin, e_sync
        if energised and (w_avg > 0.05 or m_f != 0.0) and (idle or not -NO_TORQUE_NM < m_f < NO_TORQUE_NM):
            heat_f = mot.losses(m_f, w_avg, s.t_stat_f, s.t_rot_f, v_dc)
            loss_f = heat_f[0] + heat_f[1] + heat_f[2] + heat_f[3]
            p_el_f = m_f * w_avg + loss_f
        else:
            # Off, or (eq. 3.4) given no torque: what little torque is left of the lag is lossless.
            heat_f, loss_f, p_el_f = _NO_HEAT, 0.0, (0.0 if idle else m_f * w_avg)
        return w_r1, p_el_f, p_el_r, loss_f, loss_r, heat_f, heat_r, s.e_spin, s.e_sync

    def _battery(self, s: PlantState, p_el_f: float, p_el_r: float, dt: float) -> tuple[float, float, float, float, int, int, int]:
        """The battery delivers the inverters' and the auxiliaries' power.
        -> (OCV, current, V_DC, SOC at the end, counts of saturation, discharge
        and charge limit violations)."""
        bat = self.battery
        soc0 = s.soc
        p_term = p_el_f + p_el_r + bat.aux_w
        ocv = bat.ocv(soc0)
        i_b, saturated = bat.current(ocv, p_term)
        v_dc1 = ocv - bat.r * i_b
        soc1 = soc0 - i_b * dt / bat.q_as
        # A violation is judged against the limits at the start of the step:
        # those the controller was told.
        dis_lim = bat.discharge_limit(soc0)
        chg_lim = bat.charge_limit(soc0)
        n_sat = s.n_battery_saturated + (1 if saturated else 0)
        n_dis = s.n_discharge_violation + (1 if p_term > dis_lim * 1.001 + 1.0 else 0)
        n_chg = s.n_charge_violation + (1 if -p_term > chg_lim * 1.001 + 1.0 else 0)
        return ocv, i_b, v_dc1, soc1, n_sat, n_dis, n_chg

    def _thermal(self, s: PlantState, heat_f: Heat, heat_r: Heat, dt: float) -> tuple[float, float, float, float, float]:
        """Every loss as heat into the thermal plant, or the temperatures held
        (thesis ch. 3). -> (T_stat_f, T_rot_f, T_stat_r, T_rot_r, T_cool)."""
        if self._hold:
            return s.t_stat_f, s.t_rot_f, s.t_stat_r, s.t_rot_r, s.t_cool
        sh = self._rotor_share
        return self.thermal.step(
            s.t_stat_f, s.t_rot_f, s.t_stat_r, s.t_rot_r, s.t_cool, self.ambient,
            heat_f[0] + (1.0 - sh) * heat_f[1], sh * heat_f[1] + heat_f[2],
            heat_r[0] + (1.0 - sh) * heat_r[1], sh * heat_r[1] + heat_r[2],
            heat_f[3] + heat_r[3], dt,
        )

    def _sensors(
        self, ns: PlantState, u: PlantInputs, w_r1: float, p_el_f: float, p_el_r: float,
        a_req: float, regen_req: float, friction: float,
    ) -> Sensors:
        """What the ECUs measure after the step: the new state, plus what only the step saw."""
        mot, bat = self.motor, self.battery
        v_dc1, soc1, w_f1 = ns.v_dc, ns.soc, ns.w_front
        m_max_r = mot.max_torque(w_r1, v_dc1, ns.t_rot_r)
        m_max_f = m_max_r if w_f1 == w_r1 and ns.t_rot_f == ns.t_rot_r else mot.max_torque(w_f1, v_dc1, ns.t_rot_f)
        return Sensors(
            t=ns.t, v=ns.v, accel_pedal_pct=u.accel_pedal_pct, brake_pedal_pct=u.brake_pedal_pct,
            grade_pct=u.grade_pct, w_front=w_f1, w_rear=w_r1, m_front=ns.m_front, m_rear=ns.m_rear,
            t_stat_f=ns.t_stat_f, t_rot_f=ns.t_rot_f, t_stat_r=ns.t_stat_r, t_rot_r=ns.t_rot_r, t_cool=ns.t_cool,
            i_dc_front=p_el_f / v_dc1 if v_dc1 > 0 else 0.0,
            i_dc_rear=p_el_r / v_dc1 if v_dc1 > 0 else 0.0,
            p_el_front=p_el_f, p_el_rear=p_el_r,
            v_dc=v_dc1, i_batt=ns.i_batt, soc=soc1,
            discharge_limit_w=bat.discharge_limit(soc1), charge_limit_w=bat.charge_limit(soc1),
            clutch=ns.clutch, a_brake_req=a_req, regen_request_nm=regen_req,
            friction_force_n=friction,
            max_torque_front=m_max_f, max_torque_rear=m_max_r,
            ambient_c=self.ambient,
        )

    # -- bookkeeping --------------------------------------------------------------
    def energy_balance(self, s0: PlantState, s1: PlantState) -> dict[str, float]:
        """Battery (chemical) energy against where it went, in J, between two states."""
        d = {name: getattr(s1, name) - getattr(s0, name) for name in STATE_FIELDS if name.startswith("e_")}
        d_ke = self.kinetic_energy(s1) - self.kinetic_energy(s0)
        sinks = (
            d["e_aero"] + d["e_roll"] + d["e_grade"] + d["e_brake"] + d["e_loss_front"]
            + d["e_loss_rear"] + d["e_gear"] + d["e_batt_loss"] + d["e_spin"] + d["e_aux"] + d_ke
        )
        out = dict(d)
        out["d_kinetic"] = d_ke
        out["sinks"] = sinks
        out["residual"] = d["e_batt_chem"] - sinks
        # Independent of the power integral: the charge that left, weighted by OCV.
        out["e_batt_from_soc"] = self.battery.energy_between(s1.soc, s0.soc)
        out["residual_soc"] = out["e_batt_from_soc"] - sinks
        return out
