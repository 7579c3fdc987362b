"""The energy manager's 10 ms step.

    em = EnergyManager(load_calibration(), strategy="BM13")
    out = em.step(inputs, now)

``step`` is deterministic: its outputs depend only on the inputs, ``now``
(seconds, supplied by the caller: the lock-step tick or the real-time
scheduler) and the manager's own state. It reads no clock and no socket, so
the same log replays to the same outputs bit for bit.

One step:
 1. limits: each motor's envelope at its speed and V_DC, stator derating
    (measured temperature where plausible, else the observer's), the
    battery's power limits;
 2. torque demand: accelerator pedal x available torque (pedal map), or the
    ESP-hev recuperation request while the brake is pressed (brake overrides
    the accelerator);
 3. split: the active design's u_f (ch. 3); the front clutch is commanded
    closed iff u_f > 0 and synchronisation is requested while it is not;
 4. allocation: front + rear = demand within every limit; while the front
    clutch is not closed the rear carries the demand within its limits;
 5. supervision: in SAFE_STOP (an input it cannot drive without has failed,
    see supervision.py) every torque command ramps to zero within
    ``safe_stop_ramp_s``; once the inputs are back it ramps in again over
    ``recover_ramp_s``, so a recovered pedal cannot jump the car. In INIT (an
    input it cannot drive without not yet received since power-up) every
    torque command is zero, and ramps in the same way once they have come;
 6. the thermal observer (eq. 4.6) advances on the measured torques and speeds
    (after the commands are set: it feeds the next step's derating).
"""

from __future__ import annotations

from dbc.common.units import TICK_S as DT
from firmware_py.core import observer as obs
from firmware_py.core.calfile import CalibrationError
from firmware_py.core.calibration import Calibration, Design
from firmware_py.core.limits import allocate, battery_torque_limits, derate_factor, envelope_torque
from firmware_py.core.signals import (
    LIMIT_CHARGE,
    LIMIT_DERATING,
    LIMIT_DISCHARGE,
    LIMIT_ENVELOPE,
    ClutchState,
    EcuMode,
    Inputs,
    Outputs,
)
from firmware_py.core.split import Predict, SplitState, decide


def pedal_fraction(pedal_x: tuple[float, ...], pedal_y: tuple[float, ...], pct: float) -> float:
    if pct <= pedal_x[0]:
        return pedal_y[0]
    if pct >= pedal_x[-1]:
        return pedal_y[-1]
    for j in range(1, len(pedal_x)):
        if pct <= pedal_x[j]:
            x0, x1 = pedal_x[j - 1], pedal_x[j]
            return pedal_y[j - 1] + (pedal_y[j] - pedal_y[j - 1]) * (pct - x0) / (x1 - x0)
    return pedal_y[-1]


class EnergyManager:
    def __init__(self, calibration: Calibration, strategy: str | None = None, dt: float = DT,
                 predict: Predict | None = None) -> None:
        """``predict(features, now, to_two) -> δ_p`` replaces the calibrated network of a
        predictive design (the bench's perfect-prediction oracle)."""
        self.cal = calibration
        self.design: Design = calibration.design(strategy)
        self.predict = predict
        if self.design.kind == "predictive" and predict is None:
            if calibration.predictors is None:
                raise CalibrationError(f"design {self.design.name} needs the switch predictor's weights "
                                       "(predictor.npz; opener train-predictor makes them)")
            net = calibration.predictors.network(self.design.horizon_s)
            self.predict = lambda x, now, to_two, _f=net.delta_p: _f(x)
        self.dt = dt
        self.env = calibration.motor_map.envelope
        self.mm = calibration.motor_map
        e = calibration.ecu
        self.pedal_x, self.pedal_y = e.pedal.pedal_pct, e.pedal.torque_fraction
        self.both_regen = e.both_motors_recuperate
        self.margin = e.battery.power_margin
        self.eta_guess = e.battery.efficiency_guess
        self.obs_p = e.observer
        self.derating = e.derating
        self.sup = e.supervision
        self.reset()

    @property
    def strategy(self) -> str:
        return self.design.name

    def reset(self) -> None:
        self.split = SplitState()
        self.observer: obs.ObserverState | None = None
        self.last: Outputs | None = None
        self.torque_scale = 1.0  # 1: torque allowed; ramps to 0 in a safe stop

    def step(self, inp: Inputs, now: float) -> Outputs:
        env, op = self.env, self.obs_p
        n_f, n_r = inp.front_speed_rpm, inp.rear_speed_rpm
        v_dc = inp.battery_voltage_v
        clutch = inp.clutch_state
        flags = 0

        if self.observer is None:
            self.observer = obs.initial_state(op, inp.front_stator_c, inp.rear_stator_c, inp.ambient_c)
        ob = self.observer

        # 1. Limits. The front runs at axle speed once coupled: use the rear speed for it
        # (a decoupled front motor's own speed says nothing about what it will meet).
        env_f = env_r = envelope_torque(env, n_r, v_dc)
        tf = _worst(inp.front_stator_c, ob.t_front, op.plausible_min_c, op.plausible_max_c)
        tr = _worst(inp.rear_stator_c, ob.t_rear, op.plausible_min_c, op.plausible_max_c)
        der_f = derate_factor(self.derating, tf)
        der_r = derate_factor(self.derating, tr)
        if der_f < 1.0 or der_r < 1.0:
            flags |= LIMIT_DERATING
        lim_f, lim_r = env_f * der_f, env_r * der_r
        dis_w = inp.discharge_limit_kw * 1000.0 * self.margin
        chg_w = inp.charge_limit_kw * 1000.0 * self.margin
        bat_trac, bat_regen = battery_torque_limits(n_r, dis_w, chg_w, self.eta_guess)

        # 2. Torque demand.
        if inp.brake_pedal_pct > 0.0:
            demand = inp.regen_request_nm if inp.regen_request_nm < 0.0 else 0.0
            regen_cap = lim_r + (lim_f if self.both_regen else 0.0)
            if -demand > regen_cap:
                demand, flags = -regen_cap, flags | LIMIT_ENVELOPE
            if -demand > bat_regen:
                demand, flags = -bat_regen, flags | LIMIT_CHARGE
        else:
            available = lim_f + lim_r
            if available > bat_trac:
                available, flags = bat_trac, flags | LIMIT_DISCHARGE
            demand = pedal_fraction(self.pedal_x, self.pedal_y, inp.accel_pedal_pct) * available

        # 3. Split (the design's decision; the front clutch follows u_f).
        u_f, self.split = decide(self.design, self.mm, self.split, demand, n_r, v_dc,
                                 ob.t_front, ob.t_rear, now, self.both_regen, min(lim_f, lim_r),
                                 inp.accel_pedal_pct, inp.road_grade_pct, self.predict)
        close = u_f > 0.0
        closed = clutch == ClutchState.CLOSED

        # 4. Allocation within the limits.
        if demand < 0.0 and not self.both_regen:
            m_f, m_r = allocate(demand, 0.0, 0.0, lim_r)
        elif closed:
            m_f, m_r = allocate(demand, u_f, lim_f, lim_r)
        else:
            m_f, m_r = allocate(demand, 0.0, 0.0, lim_r)  # front not on the axle (yet)
        if (m_f + m_r) != demand:
            flags |= LIMIT_ENVELOPE

        # 5. Safe stop: ramp every torque to zero (and back in after recovery).
        mode = inp.supervision_mode
        if mode == EcuMode.INIT:
            self.torque_scale = 0.0  # inputs not all heard yet: hold zero, ramp in once they are
        elif mode == EcuMode.SAFE_STOP:
            self.torque_scale = max(0.0, self.torque_scale - self.dt / self.sup.safe_stop_ramp_s)
        elif self.torque_scale < 1.0:
            self.torque_scale = min(1.0, self.torque_scale + self.dt / self.sup.recover_ramp_s)
        if self.torque_scale < 1.0:
            m_f *= self.torque_scale
            m_r *= self.torque_scale

        # 6. Thermal observer on the measured torques and speeds (a stator sensor
        # whose temperature frame is not valid does not correct it).
        self.observer = ob = obs.step(op, ob, self.dt, now, n_f, inp.front_torque_nm, n_r, inp.rear_torque_nm,
                                      inp.ambient_c, inp.front_stator_c, inp.rear_stator_c,
                                      inp.front_stator_valid, inp.rear_stator_valid)

        out = Outputs(
            torque_cmd_front_nm=m_f, torque_cmd_rear_nm=m_r, front_clutch_close=close,
            sync_request=close and not closed, u_f=u_f,
            split_mode=(2 if u_f >= 1.0 else (1 if u_f > 0.0 else 0)),
            ecu_mode=int(mode), switch_count=self.split.switches, torque_demand_nm=demand,
            t_stat_front_est_c=ob.t_front, t_stat_rear_est_c=ob.t_rear, t_cool_est_c=ob.t_cool,
            observer_closed_loop=ob.front.plausible or ob.rear.plausible,
            front_stator_plausible=ob.front.plausible, rear_stator_plausible=ob.rear.plausible,
            derate_front=der_f, derate_rear=der_r, limit_flags=flags,
        )
        self.last = out
        return out


def _worst(meas: float, est: float, lo: float, hi: float) -> float:
    """The hotter of a plausible measurement and the estimate: derate on the safe side."""
    if meas == meas and lo <= meas <= hi:
        return meas if meas > est else est
    return est
