"""The plant: one step of the whole vehicle at the fixed 10 ms step.

    plant = Plant(params, PlantOptions(...))
    state = plant.initial_state()
    state, sensors = plant.step(state, inputs, dt)

``step`` is a function of (state, inputs, dt) only: it reads no clock and keeps
nothing between calls, so runs are reproducible and any state can be saved,
copied and resumed.

Order within a step (zero-order hold on every input):
 1. ESP-hev turns the brake pedal into a requested deceleration and a
    recuperation request (from the motors' envelope and the battery limit);
 2. each axle's torque follows its command through a first-order lag, inside
    the envelope; the front axle gets torque only with its dog clutch closed;
 3. the friction brakes make up the requested deceleration from the *actual*
    motor torque;
 4. the front clutch moves through open -> synchronising -> engaging -> closed
    (and closed -> disengaging -> open); a decoupled front motor spins down by
    its own drag; synchronising costs battery energy (rotor inertia + losses);
 5. the vehicle speed integrates eq. 2.1 with the rotating inertias;
 6. the battery delivers the inverters' power: current, V_DC sag, SOC;
 7. the thermal plant takes every loss as heat.

Energy bookkeeping: forces are constant over a step, so every work term is
force x mean speed x dt and the kinetic-energy change equals the net work
exactly. The balance battery = road loads + friction + losses + ΔKE therefore
closes to rounding error; a drift in it means a bookkeeping bug.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import IntEnum

from vehicle_sim.plant.battery import Battery
from vehicle_sim.plant.esp_hev import EspHev
from vehicle_sim.plant.longitudinal import Longitudinal
from vehicle_sim.plant.parameters import PlantParams
from vehicle_sim.plant.pmsm import PMSM
from vehicle_sim.plant.thermal import ThermalPlant

DT = 0.01  # s, the fixed step of the rig


class Clutch(IntEnum):
    OPEN = 0
    SYNCHRONISING = 1
    ENGAGING = 2
    CLOSED = 3
    DISENGAGING = 4


@dataclass(frozen=True)
class PlantOptions:
    """How the plant is run (not what it is: that is the parameter file).

    sync: model the front dog clutch's speed synchronisation and spin-down
        (thesis §3.3.3). Off gives the ideal clutch of thesis §3.2: the front
        motor couples and decouples instantly and costs nothing while open.
    hold_temperatures_c: keep every motor temperature fixed at this value
        (thesis ch. 3 runs all strategies at 60 °C); None runs the thermal plant.
    """

    sync: bool = True
    hold_temperatures_c: float | None = None
    initial_soc: float | None = None
    ambient_c: float | None = None
    initial_temperatures_c: tuple[float, float, float, float, float] | None = None  # Tf_stat, Tr_stat, T_cool, Tf_rot, Tr_rot
    both_motors_recuperate: bool | None = None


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
SENSOR_FIELDS = tuple(f.name for f in fields(Sensors))


class Plant:
    def __init__(self, params: PlantParams, options: PlantOptions | None = None) -> None:
        self.params = params
        self.options = options or PlantOptions()
        self.motor = PMSM(params.pmsm)          # both motors are identical (thesis ch. 2)
        self.battery = Battery(params.battery)
        self.esp = EspHev(params.esp_hev)
        self.lon = Longitudinal(params.vehicle, params.driveline, params.pmsm)
        self.thermal = ThermalPlant(params.thermal)
        c = params.clutch
        self.sync_torque = c.sync_torque_nm
        self.sync_gain = c.sync_speed_gain_per_s
        self.sync_tol = c.sync_tolerance_rad_s
        self.t_engage = c.engage_time_s
        self.t_settle = c.sync_settle_time_s
        self.t_disengage = c.disengage_time_s
        self.tau = params.driveline.torque_time_constant_s
        self.j_front = self.lon.j_motor_side
        o = self.options
        self.ambient = params.thermal.ambient_c if o.ambient_c is None else o.ambient_c
        self.both_regen = params.esp_hev.both_motors_recuperate if o.both_motors_recuperate is None else o.both_motors_recuperate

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
            return a_req, 0.0
        lon, mot = self.lon, self.motor
        w_r = s.v * lon.ratio / lon.r
        gen_lim = mot.max_torque(w_r, s.v_dc)
        if self.both_regen and (s.clutch == Clutch.CLOSED or not self.options.sync):
            gen_lim *= 2.0
        chg = self.battery.charge_limit(s.soc)
        return a_req, self.esp.regen_request(a_req, s.v, lon.mass, lon.r, lon.ratio, lon.eta, w_r, gen_lim, chg)

    # -- the step ---------------------------------------------------------------
    def step(self, s: PlantState, u: PlantInputs, dt: float = DT) -> tuple[PlantState, Sensors]:
        lon, mot, bat, esp = self.lon, self.motor, self.battery, self.esp
        sync_model = self.options.sync
        v0 = s.v
        v_dc = s.v_dc
        w_r0 = v0 * lon.ratio / lon.r
        soc0 = s.soc
        chg_lim = bat.charge_limit(soc0)
        dis_lim = bat.discharge_limit(soc0)

        # 1. ESP-hev: requested brake deceleration and what recuperation may take.
        clutch = s.clutch
        m_max_r = mot.max_torque(w_r0, v_dc)
        w_f0 = s.w_front if sync_model else w_r0
        m_max_f = mot.max_torque(w_f0, v_dc)
        a_req, regen_req = self.esp_request(s, u.brake_pedal_pct)

        # 2. Front clutch state machine: it decides what the front axle does this step.
        timer = s.clutch_timer
        n_syncs = s.n_syncs
        want = u.front_clutch_close
        if not sync_model:
            new_clutch = int(Clutch.CLOSED if want else Clutch.OPEN)
            front_torque_ok = want
        else:
            new_clutch = clutch
            if clutch == Clutch.CLOSED:
                if not want:
                    new_clutch, timer = int(Clutch.DISENGAGING), self.t_disengage
            elif clutch == Clutch.DISENGAGING:
                if want:
                    new_clutch = int(Clutch.CLOSED)
                else:
                    timer -= dt
                    if timer <= 1e-9:
                        new_clutch, timer = int(Clutch.OPEN), 0.0
            elif clutch == Clutch.OPEN:
                if want or u.sync_request:
                    new_clutch, timer = int(Clutch.SYNCHRONISING), 0.0
                    n_syncs += 1
            elif clutch == Clutch.SYNCHRONISING:
                if not (want or u.sync_request):
                    new_clutch, timer = int(Clutch.OPEN), 0.0
                elif abs(w_r0 - s.w_front) < self.sync_tol:
                    # The slip must stay inside the tolerance for a settle time before the teeth move.
                    timer += dt
                    if want and timer >= self.t_settle - 1e-9:
                        new_clutch, timer = int(Clutch.ENGAGING), self.t_engage
                else:
                    timer = 0.0
            elif clutch == Clutch.ENGAGING:
                if not want:
                    new_clutch = int(Clutch.OPEN)
                else:
                    timer -= dt
                    if timer <= 1e-9:
                        new_clutch, timer = int(Clutch.CLOSED), 0.0
            # Torque passes only through a closed clutch that stays closed.
            front_torque_ok = clutch == Clutch.CLOSED and new_clutch == Clutch.CLOSED
        # Does the front rotor turn with the axle during this step? With the ideal
        # clutch it always does (losslessly while open); with synchronisation only
        # while the dog teeth are in.
        coupled_during = (not sync_model) or clutch == Clutch.CLOSED or clutch == Clutch.DISENGAGING

        # 3. Torque dynamics per axle, inside the envelope.
        alpha = 1.0 - math.exp(-dt / self.tau) if self.tau > 0 else 1.0
        cmd_r = u.torque_cmd_rear_nm
        if cmd_r != cmd_r:  # NaN: the inverter ignores an unusable command
            cmd_r = 0.0
        clamped = cmd_r > m_max_r + 0.5 or cmd_r < -m_max_r - 0.5
        cmd_r = m_max_r if cmd_r > m_max_r else (-m_max_r if cmd_r < -m_max_r else cmd_r)
        m_r = s.m_rear + (cmd_r - s.m_rear) * alpha
        cmd_f = u.torque_cmd_front_nm if front_torque_ok else 0.0
        if cmd_f != cmd_f:
            cmd_f = 0.0
        clamped = clamped or cmd_f > m_max_f + 0.5 or cmd_f < -m_max_f - 0.5
        cmd_f = m_max_f if cmd_f > m_max_f else (-m_max_f if cmd_f < -m_max_f else cmd_f)
        m_f = s.m_front + (cmd_f - s.m_front) * alpha
        if sync_model:
            # Torque reaches the axle only while the teeth are in.
            front_energised = coupled_during
            if not coupled_during:
                m_f = 0.0
        else:
            # Ideal clutch: the front decouples as soon as its torque has decayed
            # (same lag as any torque change, so no torque hole at a switch).
            front_energised = new_clutch == Clutch.CLOSED or abs(m_f) > 0.5
            if not front_energised:
                m_f = 0.0

        # 4. Forces. Friction brakes make up the requested deceleration from the
        # motors' actual torque (they cannot push).
        f_motor = lon.wheel_force(m_r) + lon.wheel_force(m_f)
        f_brake_req = lon.mass * a_req
        friction = f_brake_req + f_motor if f_brake_req > 0.0 else 0.0
        if friction < 0.0:
            friction = 0.0
        f_roll, f_grade = lon.grade_forces(u.grade_pct)
        f_aero = lon.aero(v0, u.wind_ms)
        if v0 <= 0.0:
            f_roll = 0.0  # static at standstill: the stop clamp below holds the car

        # 5. Vehicle speed (eq. 2.1).
        m_eq = lon.equivalent_mass(coupled_during)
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
        v_avg = 0.5 * (v0 + v1)
        w_avg = v_avg * lon.ratio / lon.r
        w_r1 = v1 * lon.ratio / lon.r

        # Electrical power of each motor; temperatures from the start of the step.
        tsf, trf, tsr, trr = s.t_stat_f, s.t_rot_f, s.t_stat_r, s.t_rot_r
        if w_avg > 0.05 or m_r != 0.0:
            lr = mot.losses(m_r, w_avg, tsr, trr, v_dc)
        else:
            lr = (0.0, 0.0, 0.0, 0.0)  # inverter in standby at standstill
        loss_r = lr[0] + lr[1] + lr[2] + lr[3]
        p_el_r = m_r * w_avg + loss_r

        e_spin = s.e_spin
        e_sync = s.e_sync
        heat_f_cu = heat_f_iron = heat_f_mech = heat_f_inv = 0.0
        loss_f = p_el_f = 0.0
        if coupled_during:
            w_f1 = w_r1
            if front_energised and (w_avg > 0.05 or m_f != 0.0):
                heat_f_cu, heat_f_iron, heat_f_mech, heat_f_inv = mot.losses(m_f, w_avg, tsf, trf, v_dc)
                loss_f = heat_f_cu + heat_f_iron + heat_f_mech + heat_f_inv
                p_el_f = m_f * w_avg + loss_f
        else:
            wf0 = s.w_front
            drag = mot.drag_torque(wf0, trf) if wf0 > 0.0 else 0.0
            if clutch == Clutch.OPEN or new_clutch == Clutch.OPEN:
                # Decoupled, inverter off: the rotor spins down on its own drag.
                w_f1 = wf0 - drag / self.j_front * dt
                if w_f1 < 0.0:
                    w_f1 = 0.0
                de = 0.5 * self.j_front * (wf0 * wf0 - w_f1 * w_f1)
                e_spin += de
                iron, mech = mot.drag_losses(wf0, trf)
                tot = iron + mech
                heat_f_iron = de / dt * iron / tot if tot > 0.0 else 0.0
                heat_f_mech = de / dt - heat_f_iron
            else:
                # Synchronising, then engaging: the inverter speed-controls the free rotor.
                if clutch == Clutch.ENGAGING:
                    w_f1 = w_r1  # teeth moving in: the rotor follows the axle
                    m_em = self.j_front * (w_f1 - wf0) / dt + drag
                else:
                    m_em = self.j_front * self.sync_gain * (w_r1 - wf0) + drag
                    m_em = self.sync_torque if m_em > self.sync_torque else (-self.sync_torque if m_em < -self.sync_torque else m_em)
                    w_f1 = wf0 + (m_em - drag) / self.j_front * dt
                    if w_f1 < 0.0:
                        w_f1 = 0.0
                wf_avg = 0.5 * (wf0 + w_f1)
                heat_f_cu, iron, mech, heat_f_inv = mot.losses(m_em, wf_avg, tsf, trf, v_dc)
                drag_w = drag * wf_avg
                tot = iron + mech
                heat_f_iron = drag_w * iron / tot if tot > 0.0 else 0.0
                heat_f_mech = drag_w - heat_f_iron
                loss_f = heat_f_cu + heat_f_inv + drag_w
                # Kinetic energy of the rotor + every loss, exactly: J w dw = ΔKE.
                p_el_f = 0.5 * self.j_front * (w_f1 * w_f1 - wf0 * wf0) / dt + loss_f
                e_sync += p_el_f * dt

        # 6. Battery.
        p_term = p_el_f + p_el_r + bat.aux_w
        ocv = bat.ocv(soc0)
        i_b, saturated = bat.current(ocv, p_term)
        v_dc1 = ocv - bat.r * i_b
        soc1 = soc0 - i_b * dt / bat.q_as
        n_sat = s.n_battery_saturated + (1 if saturated else 0)
        n_dis = s.n_discharge_violation + (1 if p_term > dis_lim * 1.001 + 1.0 else 0)
        n_chg = s.n_charge_violation + (1 if -p_term > chg_lim * 1.001 + 1.0 else 0)

        # 7. Thermal plant (or held temperatures, thesis ch. 3).
        if self.options.hold_temperatures_c is None:
            sh = self.params.pmsm.iron_loss_rotor_share
            tsf, trf, tsr, trr, tc = self.thermal.step(
                tsf, trf, tsr, trr, s.t_cool, self.ambient,
                heat_f_cu + (1.0 - sh) * heat_f_iron, sh * heat_f_iron + heat_f_mech,
                lr[0] + (1.0 - sh) * lr[1], sh * lr[1] + lr[2],
                heat_f_inv + lr[3], dt,
            )
        else:
            tc = s.t_cool

        # Energy accumulators: each work term is force x mean speed x dt.
        dx = v_avg * dt
        w_wheel_f = lon.wheel_force(m_f) * dx if coupled_during else 0.0
        w_wheel_r = lon.wheel_force(m_r) * dx
        p_mot_f = m_f * w_avg if coupled_during else 0.0
        trac = (w_wheel_f if w_wheel_f > 0 else 0.0) + (w_wheel_r if w_wheel_r > 0 else 0.0)
        regen = (-w_wheel_f if w_wheel_f < 0 else 0.0) + (-w_wheel_r if w_wheel_r < 0 else 0.0)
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
            n_battery_saturated=n_sat, n_syncs=n_syncs,
            n_torque_clamped=s.n_torque_clamped + (1 if clamped else 0),
        )
        w_f_meas = w_f1
        sensors = Sensors(
            t=ns.t, v=v1, accel_pedal_pct=u.accel_pedal_pct, brake_pedal_pct=u.brake_pedal_pct,
            grade_pct=u.grade_pct, w_front=w_f_meas, w_rear=w_r1, m_front=m_f, m_rear=m_r,
            t_stat_f=tsf, t_rot_f=trf, t_stat_r=tsr, t_rot_r=trr, t_cool=tc,
            i_dc_front=p_el_f / v_dc1 if v_dc1 > 0 else 0.0,
            i_dc_rear=p_el_r / v_dc1 if v_dc1 > 0 else 0.0,
            p_el_front=p_el_f, p_el_rear=p_el_r,
            v_dc=v_dc1, i_batt=i_b, soc=soc1,
            discharge_limit_w=bat.discharge_limit(soc1), charge_limit_w=bat.charge_limit(soc1),
            clutch=new_clutch, a_brake_req=a_req, regen_request_nm=regen_req,
            friction_force_n=friction,
            max_torque_front=mot.max_torque(w_f_meas, v_dc1), max_torque_rear=mot.max_torque(w_r1, v_dc1),
            ambient_c=self.ambient,
        )
        return ns, sensors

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
