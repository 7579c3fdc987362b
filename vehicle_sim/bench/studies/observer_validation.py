"""Validation of the ECU's thermal observer against the plant (thesis §4.5.1, fig. 4.6/4.7).

The plant's thermal model (stator, rotor and coolant nodes, fan, losses as heat)
plays the measured vehicle; the ECU's observer (eq. 4.6, rotor temperatures
held constant, §4.2.2) runs open loop on the torques and speeds of the same
run, as the thesis ran its model on logged data. Reported per run: the stator
temperature error and the efficiency error it causes, |η(T_model) - η(T_meas)|
with the plant's PMSM model at the run's torque, speed and V_DC (rotor: the
observer's constant against the plant's actual rotor temperature).

``fit`` re-fits α, β, γ, δ by least squares (scipy.optimize.least_squares) on
runs' logged data at ΔT = 1 s, when the thesis's values miss the targets
(±10 °C, 0.8 % efficiency) on our plant.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dbc.common.units import TICK_S
from firmware_py.core import observer as obs
from firmware_py.core.calibration import ObserverParams, load_calibration
from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.driving.driver import DriverParams
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions
from vehicle_sim.plant.parameters import load_params
from vehicle_sim.plant.pmsm import PMSM

RPM = math.pi / 30.0
TEMP_TARGET_K = 10.0
ETA_TARGET_PCT = 0.8


@dataclass(frozen=True)
class ValidationRun:
    name: str
    cycle: str
    ambient_c: float
    init: tuple[float, float, float, float, float]   # plant: Tf_stat, Tr_stat, T_cool, Tf_rot, Tr_rot
    strategy: str = "BM13"
    repeats: int = 1                                  # the cycle driven this many times back to back


RUNS = (
    # fig. 4.6: a cold start, -8 °C ambient, everything soaked to 5 °C
    ValidationRun("cold start, FTP-75", "ftp75", -8.0, (5, 5, 5, 5, 5)),
    ValidationRun("cold start, Artemis rural", "artemis-rural", -8.0, (5, 5, 5, 5, 5)),
    ValidationRun("warm, Artemis motorway x2", "artemis-motorway130", 25.0, (40, 40, 35, 40, 40), repeats=2),
    ValidationRun("hot, US06 x3", "us06", 30.0, (60, 60, 50, 60, 60), repeats=3),
)


@dataclass
class Trace:
    run: ValidationRun
    t: np.ndarray
    m_f: np.ndarray
    m_r: np.ndarray
    w_f: np.ndarray
    w_r: np.ndarray
    v_dc: np.ndarray
    t_stat_f: np.ndarray   # plant ("measured")
    t_stat_r: np.ndarray
    t_rot_f: np.ndarray
    t_rot_r: np.ndarray
    t_cool: np.ndarray


def record(run: ValidationRun, params=None, seed: int = 0) -> Trace:
    """Drive the run closed loop with the ECU against the plant's thermal model."""
    params = params or load_params()
    cyc = get_cycle(run.cycle)
    if run.repeats > 1:
        cyc = cyc.repeated(run.repeats)
    opts = PlantOptions(sync=True, ambient_c=run.ambient_c, initial_temperatures_c=run.init)
    s = run_offline(cyc, ecu_factory(load_calibration(), run.strategy), params, opts,
                    driver=DriverParams(noise_seed=seed)).series
    return Trace(run, s["t"], s["m_f"], s["m_r"], s["w_f"], s["w_r"], s["v_dc"], s["t_stat_f"], s["t_stat_r"],
                 s["t_rot_f"], s["t_rot_r"], s["t_cool"])


def open_loop(p: ObserverParams, tr: Trace, dt: float = TICK_S) -> tuple[np.ndarray, np.ndarray]:
    """The ECU's observer step, open loop (no correction), over the trace: estimated stators."""
    p = dataclasses.replace(p, correction_gain_per_s=0.0)
    st = obs.initial_state(p, float(tr.t_stat_f[0]), float(tr.t_stat_r[0]), tr.run.ambient_c)
    st = obs.ObserverState(st.t_front, st.t_rear, float(tr.t_cool[0]), st.front, st.rear)
    n = len(tr.t)
    ef, er = np.empty(n), np.empty(n)
    nf, nr = tr.w_f / RPM, tr.w_r / RPM
    mf, mr = tr.m_f.tolist(), tr.m_r.tolist()
    nfl, nrl = nf.tolist(), nr.tolist()
    amb = tr.run.ambient_c
    for k in range(n):
        ef[k], er[k] = st.t_front, st.t_rear
        st = obs.step(p, st, dt, k * dt, nfl[k], mf[k], nrl[k], mr[k], amb)
    return ef, er


def efficiency_error(tr: Trace, est_f, est_r, rotor_f, rotor_r, params=None,
                     min_power_w: float = 2000.0) -> tuple[np.ndarray, np.ndarray]:
    """|η(model temperatures) - η(plant temperatures)| in percentage points, per motor, where the
    motor moves at least ``min_power_w`` of mechanical power (η is not meaningful near zero).
    ``rotor_*``: the model's rotor temperature, a constant or the plant's own trace."""
    mot = PMSM((params or load_params()).pmsm)
    out = []
    for m, w, tm, ts, trot, rc in ((tr.m_f, tr.w_f, est_f, tr.t_stat_f, tr.t_rot_f, rotor_f),
                                   (tr.m_r, tr.w_r, est_r, tr.t_stat_r, tr.t_rot_r, rotor_r)):
        pm = m * w
        sel = np.abs(pm) >= min_power_w
        rc = np.broadcast_to(np.asarray(rc, dtype=float), m.shape)[sel]
        l_mod = mot.loss_array(m[sel], w[sel], tm[sel], rc, tr.v_dc[sel])
        l_meas = mot.loss_array(m[sel], w[sel], ts[sel], trot[sel], tr.v_dc[sel])
        p = pm[sel]
        eta = lambda loss: np.where(p > 0, p / (p + loss), (p + loss) / p)  # noqa: E731 (eq. 3.2 / 3.3)
        out.append(100.0 * np.abs(eta(l_mod) - eta(l_meas)))
    return out[0], out[1]


# -- re-fit -------------------------------------------------------------------------------
def _simulate_1s(theta, tr: Trace, stride: int):
    a, b, g, d = theta
    qf = np.abs(tr.w_f * tr.m_f)[::stride]
    qr = np.abs(tr.w_r * tr.m_r)[::stride]
    n = len(qf)
    dt = stride * 0.01
    tf, trr, tc = float(tr.t_stat_f[0]), float(tr.t_stat_r[0]), float(tr.t_cool[0])
    out = np.empty((n, 2))
    amb = tr.run.ambient_c
    for k in range(n):
        out[k] = tf, trr
        tf, trr, tc = (tf + dt * (-a * (tf - tc) + b * qf[k]), trr + dt * (-a * (trr - tc) + b * qr[k]),
                       tc + dt * (g * ((tf + trr) / 2 - tc) - d * (tc - amb)))
    return out


MAX_RATE_PER_S = 0.2   # bound on α, γ, δ: keeps the fastest eigenvalue near -0.4 1/s, eq. 4.15 then allows ΔT ~ 5 s


def fit(traces: list[Trace], start: ObserverParams, stride: int = 100,
        max_rate_per_s: float = MAX_RATE_PER_S) -> tuple[ObserverParams, dict[str, Any]]:
    """α, β, γ, δ by least squares on the stator temperatures of ``traces`` (ΔT = stride x 10 ms).

    The rates are bounded by ``max_rate_per_s``: unbounded, the coolant of our plant (radiator,
    fan) fits best as an instantaneous average, with γ and δ so large that the Euler step at the
    optimiser's ΔT = 1 s sits on the stability limit of eq. 4.15."""
    from scipy.optimize import least_squares  # deferred: scipy.optimize costs ~1.3 s to import

    x0 = np.array([start.alpha_per_s, start.beta_c_per_ws, start.gamma_per_s, start.delta_per_s])
    scale = x0.copy()

    def resid(z):
        theta = z * scale
        r = [(_simulate_1s(theta, tr, stride) - np.stack([tr.t_stat_f[::stride], tr.t_stat_r[::stride]], axis=1)).ravel()
             for tr in traces]
        return np.concatenate(r)

    # Trial points far out make the Euler model unstable (overflow); least_squares rejects those steps.
    with np.errstate(over="ignore", invalid="ignore"):
        hi = np.array([max_rate_per_s, np.inf, max_rate_per_s, max_rate_per_s]) / scale
    lo = np.full(4, 1e-3)
    x_start = np.clip(np.ones(4), lo, hi * 0.999)
    res = least_squares(resid, x_start, bounds=(lo, hi), x_scale="jac")
    a, b, g, d = res.x * scale
    fitted = dataclasses.replace(start, alpha_per_s=float(a), beta_c_per_ws=float(b), gamma_per_s=float(g),
                                 delta_per_s=float(d))
    return fitted, {"rms_k": float(np.sqrt(np.mean(res.fun ** 2))), "nfev": int(res.nfev), "success": bool(res.success),
                    "eigenvalues": obs.eigenvalues(fitted).tolist(), "max_stable_step_s": obs.max_stable_step(fitted)}


@dataclass
class Result:
    run: ValidationRun
    label: str
    t_err_max_k: float
    t_err_rms_k: float
    eta_err_max_pct: float      # rotor held at the run's mean rotor temperature (the thesis's choice)
    eta_err_p99_pct: float
    eta_err_stator_max_pct: float   # the stator model's share: rotor as in the plant on both sides
    eta_err_rotor60_max_pct: float  # rotor held at the ECU calibration's value instead
    est_f: np.ndarray | None = field(repr=False, default=None)
    est_r: np.ndarray | None = field(repr=False, default=None)
    eta_f: np.ndarray | None = field(repr=False, default=None)
    eta_r: np.ndarray | None = field(repr=False, default=None)

    @property
    def meets(self) -> bool:
        return self.t_err_max_k <= TEMP_TARGET_K and self.eta_err_stator_max_pct <= ETA_TARGET_PCT


def evaluate(tr: Trace, p: ObserverParams, label: str) -> Result:
    ef, er = open_loop(p, tr)
    err = np.concatenate([ef - tr.t_stat_f, er - tr.t_stat_r])

    def both(rf, rr):
        hf, hr = efficiency_error(tr, ef, er, rf, rr)
        return hf, hr, (np.concatenate([hf, hr]) if len(hf) + len(hr) else np.zeros(1))

    hf, hr, eta = both(float(np.mean(tr.t_rot_f)), float(np.mean(tr.t_rot_r)))
    eta_s = both(tr.t_rot_f, tr.t_rot_r)[2]
    eta_60 = both(p.rotor_front_c, p.rotor_rear_c)[2]
    return Result(tr.run, label, float(np.max(np.abs(err))), float(np.sqrt(np.mean(err ** 2))),
                  float(np.max(eta)), float(np.percentile(eta, 99)), float(np.max(eta_s)), float(np.max(eta_60)),
                  ef, er, hf, hr)
