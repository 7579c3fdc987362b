"""Temperature optimisation of thesis ch. 4: problem 4.3 over a cycle segment, by SQP and by DP.

    prob = build_problem("ftp75", 690, 1040, init=(50, 40, 40, 60, 50))
    sqp = solve_sqp(prob)                      # SLSQP, the thesis's fmincon
    dp = solve_dp(prob)                        # the global optimum on a grid

Problem 4.3: minimise J = Σ_k P_el,k(u_f,k) ΔT over u_f ∈ [0, 1]^n at
ΔT = 1 s, both clutches closed (§4.5.2), for the segment's torque and speed
demand, with the thermal model of eq. 4.6 inside (rotor temperatures held,
§4.2.2) and the plant's PMSM loss model for P_el (eq. 2.8; the thesis's
Simulink EM model). Algorithm 1: u_f -> M_f, M_r -> temperatures -> P_el -> J.

The demand comes from the cycle by inverse longitudinal dynamics (eq. 2.1-2.7;
the thesis pre-computed it with CRUISE): over step k the mean speed and the
acceleration give the wheel force, and with it the total motor torque M_2EM
and the motor speed. Recuperation beyond what the motors can take goes to the
friction brakes and is not in J.

Because eq. 4.6 is linear and the heat input β|ω u M| is linear in u, the
stator temperatures are affine in u: T = T_free + G u with G lower
triangular. That gives the exact gradient of J for SLSQP
(∂P/∂u at fixed temperatures by a central difference in torque, plus
Gᵀ ∂P/∂T), and a cheap re-simulation for the DP.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from scipy.linalg import toeplitz
from scipy.optimize import minimize

from dbc.common.units import RAD_S_TO_RPM, TICK_S
from firmware_py.core.calibration import load_ecu
from firmware_py.core.split import thermal_lookup
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.plant.longitudinal import Longitudinal
from vehicle_sim.plant.parameters import PlantParams, load_params
from vehicle_sim.plant.pmsm import PMSM

WH = 3600.0
DT = 1.0
DECLUTCH_BELOW = 1e-6   # with ``declutch``, a front share at or below this opens the clutch


@dataclass(frozen=True)
class Scenario:
    cycle: str
    t_from: float
    t_to: float
    init: tuple[float, float, float, float, float]   # T_f,stat, T_r,stat, T_cool, T_f,rot, T_r,rot [°C]
    figure: str
    thesis_j_kwh: float
    thesis_cycle: str


# The four examples of §4.6 (fig. 4.9-4.12), on our stand-ins for the AVL cycles.
SCENARIOS = {
    "ftp75": Scenario("ftp75", 690, 1040, (50, 40, 40, 60, 50), "4.9", 0.403, "FTP75"),
    "artemis-urban": Scenario("artemis-urban", 270, 600, (40, 30, 30, 35, 30), "4.10", 0.128, "Urban"),
    "artemis-rural": Scenario("artemis-rural", 0, 300, (40, 90, 40, 40, 50), "4.11", 0.767, "Extraurban"),
    "artemis-motorway130": Scenario("artemis-motorway130", 0, 270, (40, 45, 50, 50, 60), "4.12", 0.948, "Highway"),
}


@dataclass
class Problem:
    cycle: str
    t_from: float
    t: np.ndarray          # step start times [s]
    v: np.ndarray          # mean vehicle speed over the step [m/s]
    m: np.ndarray          # total motor torque demand M_2EM [Nm] (what the motors deliver)
    w: np.ndarray          # motor speed [rad/s]
    lo: np.ndarray         # bounds on u_f per step (feasibility: neither motor above its envelope)
    hi: np.ndarray
    init: tuple[float, float, float, float, float]
    ambient_c: float
    v_dc: float
    hold: bool             # temperatures held at their initial values (§4.5.2)
    obs: tuple[float, float, float, float]   # α, β, γ, δ of eq. 4.6
    motor: PMSM
    both_regen: bool
    friction_wh: float     # braking energy the motors could not take
    dt: float = DT
    declutch: bool = False  # u_f = 0 decouples the front motor (our vehicle): no front losses then
    # The thesis's set-up (eq. 3.4): a motor given no torque draws nothing, the front at u_f = 0 and
    # the rear at u_f = 1 alike, as if both could be decoupled.
    no_draw_at_zero: bool = False
    _G: Any = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return len(self.m)

    # -- the thermal model (eq. 4.6, Euler at ΔT, eq. 4.14) -------------------------
    def free_and_sensitivity(self):
        """(T_f free, T_r free, G_f, G_r): stator temperatures at the start of each step are
        T_free + G u; 'free' is u = 0 (all torque on the rear)."""
        if self._G is not None:
            return self._G
        n, dt = self.n, self.dt
        tf0, tr0, tc0 = self.init[:3]
        if self.hold:
            z = np.zeros((n, n))
            self._G = (np.full(n, float(tf0)), np.full(n, float(tr0)), z, z)
            return self._G
        a, b, g, d = self.obs
        A = np.array([[-a, 0.0, a], [0.0, -a, a], [g / 2, g / 2, -g - d]])
        Ad = np.eye(3) + dt * A
        q = b * np.abs(self.w * self.m)               # heat if one motor carried all of it
        x = np.array([tf0, tr0, tc0], dtype=float)
        free = np.empty((n, 3))
        for k in range(n):
            free[k] = x
            x = Ad @ x + dt * np.array([0.0, q[k], d * self.ambient_c])
        h = np.empty((n, 3))
        e = dt * np.array([1.0, -1.0, 0.0])         # u moves heat from the rear to the front
        for k in range(n):
            h[k] = e
            e = Ad @ e
        col_f = np.concatenate([[0.0], h[:-1, 0]])
        col_r = np.concatenate([[0.0], h[:-1, 1]])
        Gf = toeplitz(col_f, np.zeros(n)) * q[None, :]
        Gr = toeplitz(col_r, np.zeros(n)) * q[None, :]
        self._G = (free[:, 0], free[:, 1], Gf, Gr)
        return self._G

    def temperatures(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tf, tr, Gf, Gr = self.free_and_sensitivity()
        return tf + Gf @ u, tr + Gr @ u

    # -- energy ------------------------------------------------------------------------
    def power(self, u, tf, tr):
        """Electrical power of both motors per step [W] (P_el = M ω + losses, eq. 3.2/3.3)."""
        mot, w, m = self.motor, self.w, self.m
        rf, rr = self.init[3], self.init[4]
        lf = mot.loss_array(u * m, w, tf, rf, self.v_dc)
        lr = mot.loss_array((1.0 - u) * m, w, tr, rr, self.v_dc)
        if self.declutch or self.no_draw_at_zero:
            lf = np.where(np.asarray(u) > DECLUTCH_BELOW, lf, 0.0)
        if self.no_draw_at_zero:
            lr = np.where(np.asarray(u) < 1.0 - DECLUTCH_BELOW, lr, 0.0)
        return m * w + lf + lr

    def energy_wh(self, u: np.ndarray) -> float:
        tf, tr = self.temperatures(u)
        return float(np.sum(self.power(u, tf, tr)) * self.dt / WH)

    def objective(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        """J [Wh] and its exact gradient."""
        u = np.asarray(u, dtype=float)
        mot, w, m, vdc = self.motor, self.w, self.m, self.v_dc
        rf, rr = self.init[3], self.init[4]
        tf0, tr0, Gf, Gr = self.free_and_sensitivity()
        tf, tr = tf0 + Gf @ u, tr0 + Gr @ u
        j = float(np.sum(self.power(u, tf, tr)) * self.dt / WH)
        h = 1e-3  # Nm
        mf, mr = u * m, (1.0 - u) * m
        dlf = (mot.loss_array(mf + h, w, tf, rf, vdc) - mot.loss_array(mf - h, w, tf, rf, vdc)) / (2 * h)
        dlr = (mot.loss_array(mr + h, w, tr, rr, vdc) - mot.loss_array(mr - h, w, tr, rr, vdc)) / (2 * h)
        if self.declutch or self.no_draw_at_zero:
            dlf = np.where(u > DECLUTCH_BELOW, dlf, 0.0)   # the jump at 0 has no gradient: SQP sees one side
        if self.no_draw_at_zero:
            dlr = np.where(u < 1.0 - DECLUTCH_BELOW, dlr, 0.0)
        direct = m * (dlf - dlr)
        cf = mot.copper_loss_per_k_array(mf, w, rf, vdc)
        cr = mot.copper_loss_per_k_array(mr, w, rr, vdc)
        grad = (direct + Gf.T @ cf + Gr.T @ cr) * self.dt / WH
        return j, grad


def build_problem(cycle: str, t_from: float, t_to: float, init, ambient_c: float = 25.0,
                  params: PlantParams | None = None, obs=None, hold: bool = False, u_max: float = 1.0,
                  both_regen: bool = True, v_dc: float | None = None, dt: float = DT,
                  declutch: bool = False, setup: str = "physical") -> Problem:
    """The segment [t_from, t_to) of ``cycle`` at ΔT = dt, demand by inverse dynamics.

    ``setup="thesis"``: the thesis's EM model (docs/thesis_setup.md): no draw at zero torque
    (eq. 3.4) and the envelope of fig. 2.5 without the inverter's current limit."""
    params = params or load_params()
    if obs is None:
        o = load_ecu().observer
        obs = (o.alpha_per_s, o.beta_c_per_ws, o.gamma_per_s, o.delta_per_s)
    cyc = get_cycle(cycle)
    if not 0.0 <= t_from < t_to <= cyc.duration_s + 1e-9:
        raise ValueError(f"segment {t_from:g}-{t_to:g} s is outside {cyc.name} (0-{cyc.duration_s:g} s)")
    edges = np.arange(t_from, t_to + 1e-9, dt)
    if len(edges) < 2:
        raise ValueError(f"segment {t_from:g}-{t_to:g} s is shorter than one step of {dt:g} s")
    t_grid, v_ref, grade = cyc.resample(TICK_S)
    v_e = np.interp(edges, t_grid, v_ref)
    g_mid = np.interp(edges[:-1] + dt / 2, t_grid, grade)
    v = 0.5 * (v_e[1:] + v_e[:-1])
    acc = np.diff(v_e) / dt
    lon = Longitudinal(params.vehicle, params.driveline, params.pmsm)
    m_eq = lon.equivalent_mass(True)
    force = np.array([m_eq * a + lon.aero(vv) + sum(lon.grade_forces(gg)) for a, vv, gg in zip(acc, v, g_mid)])
    force = np.where(v > 0.05, force, 0.0)   # standing still: the brakes hold the car, the motors do nothing
    r, ratio, eta = lon.r, lon.ratio, lon.eta
    m = np.where(force >= 0.0, force * r / (ratio * eta), force * r * eta / ratio)
    w = v * ratio / r
    thesis = setup == "thesis"
    mot = PMSM(params.pmsm, current_limit=not thesis)
    vdc = float(v_dc if v_dc is not None else params.pmsm.nominal_dc_voltage_v)
    t_rot0 = max(float(init[3]), float(init[4]))   # the hotter magnet at the start bounds both motors
    lim = np.array([mot.max_torque(x, vdc, t_rot0) for x in w])
    friction = 0.0
    # Braking beyond what the motors can take (both, or the rear alone) goes to the friction brakes.
    cap = np.where(m < 0.0, lim * (2.0 if both_regen else 1.0), 2.0 * lim)
    over = np.abs(m) > cap
    if np.any(over & (m < 0.0)):
        friction = float(np.sum((np.abs(m) - cap)[over & (m < 0.0)] * w[over & (m < 0.0)]) * dt / WH)
    if np.any(over & (m > 0.0)):
        k = int(np.flatnonzero(over & (m > 0.0))[0])
        raise ValueError(f"{cycle} at {edges[k]:g} s needs {m[k]:.0f} Nm, more than both motors' {cap[k]:.0f} Nm")
    m = np.clip(m, -cap, cap)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(np.abs(m) > 1e-9, lim / np.abs(m), np.inf)
    lo = np.clip(1.0 - share, 0.0, 1.0)
    hi = np.clip(share, 0.0, 1.0)
    hi = np.minimum(hi, u_max)
    if not both_regen:
        lo = np.where(m < 0.0, 0.0, lo)
        hi = np.where(m < 0.0, 0.0, hi)
    lo = np.minimum(lo, hi)
    # ``init``: the five temperatures of Problem.init (a length a generator's tuple does not show)
    init5 = cast("tuple[float, float, float, float, float]", tuple(float(x) for x in init))
    return Problem(cycle, t_from, edges[:-1], v, m, w, lo, hi, init5, float(ambient_c),
                   vdc, hold, tuple(obs), mot, both_regen, friction, dt, declutch=declutch, no_draw_at_zero=thesis)


# -- solvers -------------------------------------------------------------------------------
@dataclass
class Solution:
    method: str
    u: np.ndarray
    j_wh: float
    wall_s: float
    iterations: int = 0
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def j_kwh(self) -> float:
        return self.j_wh / 1000.0


def solve_sqp(prob: Problem, u0=0.5, maxiter: int = 500, ftol: float = 1e-12) -> Solution:
    """SLSQP from u_f,0 (the thesis: [0.5]) within the bounds."""
    t0 = time.perf_counter()
    x0 = np.clip(np.broadcast_to(np.asarray(u0, dtype=float), (prob.n,)), prob.lo, prob.hi)
    res = minimize(prob.objective, x0, jac=True, method="SLSQP", bounds=list(zip(prob.lo, prob.hi)),
                   options={"maxiter": maxiter, "ftol": ftol})
    u = np.clip(res.x, prob.lo, prob.hi)
    return Solution("SQP (SLSQP)", u, prob.energy_wh(u), time.perf_counter() - t0, int(res.nit), str(res.message),
                    {"success": bool(res.success), "u0": float(np.mean(x0))})


def multistart_sqp(prob: Problem, starts=(0.5, 0.25, 0.75, 0.0, 1.0), seed: int = 0, random_starts: int = 2) -> tuple[Solution, list[Solution]]:
    rng = np.random.default_rng(seed)
    inits = [np.full(prob.n, s) for s in starts] + [rng.uniform(0, 1, prob.n) for _ in range(random_starts)]
    sols = [solve_sqp(prob, x0) for x0 in inits]
    best = min(sols, key=lambda s: s.j_wh)
    return best, sols


def kkt_residual(prob: Problem, u: np.ndarray, tol_bound: float = 1e-7) -> float:
    """Largest violation of the bound-constrained KKT conditions (in Wh per unit u_f): the
    gradient must vanish where u is interior, point inwards (outwards for a minimum) at a bound."""
    _, g = prob.objective(u)
    at_lo = u <= prob.lo + tol_bound
    at_hi = u >= prob.hi - tol_bound
    fixed = prob.hi - prob.lo <= tol_bound
    r = np.where(fixed, 0.0, np.where(at_lo, np.maximum(-g, 0.0), np.where(at_hi, np.maximum(g, 0.0), np.abs(g))))
    return float(np.max(r)) if len(r) else 0.0


def solve_dp(prob: Problem, du: float = 0.02, n_temp: tuple[int, int, int] = (9, 9, 5), polish: bool = True) -> Solution:
    """The global optimum on a grid: backward dynamic programming over u_f (step ``du``) and the
    thermal state (T_f, T_r, T_cool) on a regular grid over its reachable range, linear
    interpolation of the value function; then forward re-simulation of the policy on the exact
    (continuous) state, and optionally a local polish by SLSQP from it.

    The error of the grid is reported, not assumed: ``extra`` holds the DP's own estimate
    V_0(x_0) against the re-simulated energy of its policy, and the bound on the u_f
    quantisation, Σ_k |P_k(u+du/2) - 2 P_k(u) + P_k(u-du/2)| / 2 at the DP's u."""
    from scipy.interpolate import RegularGridInterpolator  # deferred: scipy.interpolate costs ~1.1 s to import

    t0 = time.perf_counter()
    n, dt = prob.n, prob.dt
    ugrid = np.round(np.arange(0.0, 1.0 + 1e-9, du), 10)
    mot, vdc = prob.motor, prob.v_dc
    rf, rr = prob.init[3], prob.init[4]
    a, b, g, d = prob.obs
    q = b * np.abs(prob.w * prob.m)
    # The reachable thermal range: envelope of the extreme policies (all front, all rear, 50:50), padded.
    trajs = []
    for uc in (0.0, 0.5, 1.0):
        trajs.append(_simulate_states(prob, np.full(n, uc)))
    allx = np.concatenate(trajs)
    lo_x, hi_x = allx.min(axis=0) - 1.0, allx.max(axis=0) + 1.0
    axes = [np.linspace(lo_x[i], hi_x[i], n_temp[i]) if not prob.hold else np.array([prob.init[i]]) for i in range(3)]
    TF, TR, TC = np.meshgrid(*axes, indexing="ij")
    sf, sr, sc = TF.ravel(), TR.ravel(), TC.ravel()
    S = len(sf)
    V_next = np.zeros(TF.shape)
    policy = np.zeros((n,) + TF.shape)
    for k in range(n - 1, -1, -1):
        feas = (ugrid >= prob.lo[k] - 1e-9) & (ugrid <= prob.hi[k] + 1e-9)
        us = ugrid[feas] if feas.any() else np.array([np.clip(0.5, prob.lo[k], prob.hi[k])])
        U = us[None, :]
        mk, wk = prob.m[k], prob.w[k]
        lf = mot.loss_array(U * mk, wk, sf[:, None], rf, vdc)
        lr = mot.loss_array((1.0 - U) * mk, wk, sr[:, None], rr, vdc)
        if prob.declutch or prob.no_draw_at_zero:
            lf = np.where(U > DECLUTCH_BELOW, lf, 0.0)
        if prob.no_draw_at_zero:
            lr = np.where(U < 1.0 - DECLUTCH_BELOW, lr, 0.0)
        P = (mk * wk + lf + lr) * dt / WH       # (S, nu)
        if prob.hold or k == n - 1:
            cont = np.zeros_like(P) if k == n - 1 else np.broadcast_to(V_next.ravel()[:, None], P.shape)
        else:
            nf = sf[:, None] + dt * (-a * (sf[:, None] - sc[:, None]) + q[k] * U)
            nr = sr[:, None] + dt * (-a * (sr[:, None] - sc[:, None]) + q[k] * (1.0 - U))
            nc = sc[:, None] + dt * (g * ((sf[:, None] + sr[:, None]) / 2 - sc[:, None]) - d * (sc[:, None] - prob.ambient_c))
            nc = np.broadcast_to(nc, P.shape)
            pts = np.stack([np.clip(nf, axes[0][0], axes[0][-1]), np.clip(nr, axes[1][0], axes[1][-1]),
                            np.clip(nc, axes[2][0], axes[2][-1])], axis=-1).reshape(-1, 3)
            interp = RegularGridInterpolator(axes, V_next, method="linear")
            cont = interp(pts).reshape(P.shape)
        tot = P + cont
        best = np.argmin(tot, axis=1)
        V_next = tot[np.arange(S), best].reshape(TF.shape)
        policy[k] = us[best].reshape(TF.shape)
    v0 = float(RegularGridInterpolator(axes, V_next, method="linear")(np.array(prob.init[:3]))[0]) if not prob.hold \
        else float(V_next.ravel()[0])
    # Forward: the policy applied to the exact state (nearest grid state's decision).
    u = np.empty(n)
    x = np.array(prob.init[:3], dtype=float)
    for k in range(n):
        idx = tuple(int(np.argmin(np.abs(axes[i] - x[i]))) for i in range(3))
        u[k] = policy[k][idx]
        x = _step_state(prob, x, u[k], q[k])
    j_grid = prob.energy_wh(u)
    # Bound on the u_f quantisation: with the stage cost locally quadratic in u over one grid
    # cell, the nearest grid point costs at most |P(u+h) - 2P(u) + P(u-h)| / 2 more (h = du/2).
    h = du / 2
    tf, tr = prob.temperatures(u)
    up, um = np.clip(u + h, prob.lo, prob.hi), np.clip(u - h, prob.lo, prob.hi)
    second = np.abs(prob.power(up, tf, tr) - 2 * prob.power(u, tf, tr) + prob.power(um, tf, tr)) / 2
    if prob.declutch or prob.no_draw_at_zero:
        # u_f = 0 (declutched) is a grid point: no quantisation there, and the stencil would straddle the jump.
        second = np.where((u <= DECLUTCH_BELOW) | (um <= DECLUTCH_BELOW), 0.0, second)
    if prob.no_draw_at_zero:
        second = np.where((u >= 1.0 - DECLUTCH_BELOW) | (up >= 1.0 - DECLUTCH_BELOW), 0.0, second)
    quant_bound_wh = float(np.sum(second) * dt / WH)
    extra = {"du": du, "grid": [len(a_) for a_ in axes], "value_wh": v0, "resimulated_wh": j_grid,
             "interpolation_gap_wh": j_grid - v0, "quantisation_bound_wh": quant_bound_wh,
             "range_c": [[float(a_[0]), float(a_[-1])] for a_ in axes]}
    sol = Solution("DP", u, j_grid, time.perf_counter() - t0, 0, "grid optimum", extra)
    if polish:
        pol = solve_sqp(prob, u)
        if pol.j_wh < sol.j_wh:
            extra["grid_wh"] = j_grid
            sol = Solution("DP + SQP polish", pol.u, pol.j_wh, time.perf_counter() - t0, pol.iterations,
                           pol.message, extra)
    return sol


def _step_state(prob: Problem, x: np.ndarray, u: float, qk: float) -> np.ndarray:
    if prob.hold:
        return x
    a, _, g, d = prob.obs
    dt = prob.dt
    tf, tr, tc = x
    return np.array([tf + dt * (-a * (tf - tc) + qk * u), tr + dt * (-a * (tr - tc) + qk * (1.0 - u)),
                     tc + dt * (g * ((tf + tr) / 2 - tc) - d * (tc - prob.ambient_c))])


def _simulate_states(prob: Problem, u: np.ndarray) -> np.ndarray:
    q = prob.obs[1] * np.abs(prob.w * prob.m)
    x = np.array(prob.init[:3], dtype=float)
    out = np.empty((prob.n + 1, 3))
    for k in range(prob.n):
        out[k] = x
        x = _step_state(prob, x, u[k], q[k])
    out[-1] = x
    return out


# -- the chapter-3 splits on the same segment -----------------------------------------------
def table_split(prob: Problem, mm, thermal: bool) -> np.ndarray:
    """The chapter-3 table u_f,opt per step, causally: read at 60 °C (temperature-blind, BM1) or at
    the model's current stator temperatures (thermal-aware; a hotter rear mirrors the table so
    the cooler front takes the larger share). Clipped to the segment's bounds."""
    n = prob.n
    u = np.empty(n)
    x = np.array(prob.init[:3], dtype=float)
    q = prob.obs[1] * np.abs(prob.w * prob.m)
    rpm = prob.w * RAD_S_TO_RPM
    for k in range(n):
        tf, tr = (x[0], x[1]) if thermal else (60.0, 60.0)
        u[k] = thermal_lookup(mm, prob.m[k], rpm[k], prob.v_dc, tf, tr, prob.both_regen)
        u[k] = min(max(u[k], prob.lo[k]), prob.hi[k])
        x = _step_state(prob, x, u[k], q[k])
    return u
