"""Chapter 4: problem 4.3, SQP, the DP baseline, the thermal-aware split, the observer's validation."""

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.optimize import check_grad

from firmware_py.core import observer as fo
from firmware_py.core.calibration import load_calibration
from firmware_py.core.split import thermal_lookup
from vehicle_sim.bench.studies import observer_validation as ov
from vehicle_sim.bench.studies import thermal_opt as to
from vehicle_sim.plant.parameters import load_params
from vehicle_sim.plant.pmsm import PMSM


@pytest.fixture(scope="module")
def cal():
    return load_calibration()


@pytest.fixture(scope="module")
def seg():
    # 90 s of the fig. 4.9 scenario: short enough for a test, with real heating
    s = to.SCENARIOS["ftp75"]
    return to.build_problem(s.cycle, s.t_from, s.t_from + 90, s.init)


def test_the_vectorised_loss_is_the_scalar_one():
    mot = PMSM(load_params().pmsm)
    rng = np.random.default_rng(0)
    m = rng.uniform(-210, 210, 500)
    w = rng.uniform(0, 1100, 500)         # up to ~10 500 rpm: deep into field weakening
    ts, tr = rng.uniform(-20, 150, 500), rng.uniform(-20, 150, 500)
    v = rng.uniform(250, 400, 500)
    ref = np.array([mot.loss(*x) for x in zip(m, w, ts, tr, v)])
    assert mot.loss_array(m, w, ts, tr, v) == pytest.approx(ref, rel=1e-12)


def test_the_energy_equals_a_re_simulation_through_the_plant_model_and_the_ecu_observer(seg, cal):
    """J of the optimiser's vectorised, affine model = a step-by-step re-simulation: the ECU's own
    observer step (eq. 4.6, Euler) for the temperatures, the plant's scalar PMSM for P_el."""
    u = to.solve_sqp(seg).u
    p = dataclasses.replace(cal.ecu.observer, correction_gain_per_s=0.0)
    st = fo.ObserverState(seg.init[0], seg.init[1], seg.init[2], fo.SensorCheck(), fo.SensorCheck())
    mot = seg.motor
    e = 0.0
    rpm = seg.w * 30 / math.pi
    tf_model, tr_model = seg.temperatures(u)
    for k in range(seg.n):
        assert st.t_front == pytest.approx(tf_model[k], abs=1e-9) and st.t_rear == pytest.approx(tr_model[k], abs=1e-9)
        mf, mr = u[k] * seg.m[k], (1 - u[k]) * seg.m[k]
        e += (mot.electric_power(mf, seg.w[k], st.t_front, seg.init[3], seg.v_dc)
              + mot.electric_power(mr, seg.w[k], st.t_rear, seg.init[4], seg.v_dc)) * seg.dt
        st = fo.step(p, st, seg.dt, k * seg.dt, rpm[k], mf, rpm[k], mr, seg.ambient_c)
    assert seg.energy_wh(u) == pytest.approx(e / 3600.0, rel=1e-10)


def test_the_gradient_is_exact(seg):
    u = np.random.default_rng(2).uniform(seg.lo, seg.hi)
    g = seg.objective(u)[1]
    err = check_grad(lambda x: seg.objective(x)[0], lambda x: seg.objective(x)[1], u, epsilon=1e-6)
    assert err < 1e-3 * np.linalg.norm(g)


def test_kkt_conditions_hold_at_the_slsqp_solution(seg):
    sol = to.solve_sqp(seg)
    assert sol.extra["success"], sol.message
    _, g = seg.objective(sol.u)
    assert to.kkt_residual(seg, sol.u) < 1e-4 * np.max(np.abs(g)) + 1e-6
    # and it is a minimum along random feasible directions, not just a stationary point
    rng = np.random.default_rng(1)
    for _ in range(5):
        d = rng.normal(size=seg.n) * 0.02
        assert seg.energy_wh(np.clip(sol.u + d, seg.lo, seg.hi)) >= sol.j_wh - 1e-9


@pytest.mark.parametrize("declutch", [False, True])
def test_the_dp_optimum_is_never_worse_than_sqp(declutch):
    s = to.SCENARIOS["artemis-rural"]
    prob = to.build_problem(s.cycle, 90, 180, s.init, declutch=declutch)
    sqp = to.solve_sqp(prob)
    dp = to.solve_dp(prob, n_temp=(5, 5, 3))
    assert dp.j_wh <= sqp.j_wh * (1 + 1e-9)
    assert dp.j_wh == pytest.approx(prob.energy_wh(dp.u), rel=1e-12)   # its energy is its u's, re-simulated
    g = dp.extra
    assert g["quantisation_bound_wh"] >= 0 and abs(g["interpolation_gap_wh"]) < 0.01 * dp.j_wh
    if declutch:
        assert dp.j_wh < 0.99 * sqp.j_wh   # the jump at u_f = 0 that SQP cannot see


def test_held_temperatures_and_the_chapter_3_check(cal):
    prob = to.build_problem("nedc", 0, 200, (60,) * 5, hold=True, u_max=0.5, both_regen=False)
    assert np.all(prob.hi <= 0.5) and np.all(prob.hi[prob.m < 0] == 0)
    tf, tr = prob.temperatures(np.full(prob.n, 0.3))
    assert np.all(tf == 60) and np.all(tr == 60)
    sqp = to.solve_sqp(prob, 0.25)
    lut = prob.energy_wh(to.table_split(prob, cal.motor_map, thermal=False))
    assert abs(sqp.j_wh / lut - 1) < 0.005          # §4.5.2: within 0.5 % (thesis 0.3 %)


def test_the_euler_step_of_the_optimiser_honours_eq_4_15(cal):
    o = cal.ecu.observer
    assert fo.euler_stable(o, to.DT) and fo.max_stable_step(o) > to.DT


def test_thermal_lookup_reads_the_table_at_the_temperatures_and_mirrors_for_a_hotter_rear(cal):
    mm = cal.motor_map
    m, n, v = 150.0, 3000.0, 360.0
    cold_front = thermal_lookup(mm, m, n, v, 20.0, 140.0, False)
    hot_front = thermal_lookup(mm, m, n, v, 140.0, 20.0, False)
    assert hot_front <= 0.5 <= cold_front and cold_front == pytest.approx(1.0 - hot_front)
    assert thermal_lookup(mm, -50.0, n, v, 20.0, 140.0, False) == 0.0       # rear-only recuperation


def test_thermal_design_runs_in_the_ecu_through_opener_simulate(opener_process):
    r = opener_process("simulate", "--cycle", "nedc", "--duration", "120", "--strategy", "THERMAL", "--json",
                       "--no-reference")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["strategy"] == "THERMAL" and d["dsoc_pct"] > 0 and d["switches"] > 0


def test_opener_optimize_json_and_files(tmp_path, opener_process):
    r = opener_process("optimize", "--cycle", "nedc", "--from", "0", "--to", "80", "--hold-temperatures", "--dp",
                       "--json", "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("j_kwh", "lut_kwh", "dp_kwh", "fifty_kwh", "kkt_residual_wh"):
        assert isinstance(d[k], float)
    assert "blind_kwh" not in d                     # held at 60 °C the table is read where it is blind
    assert d["dp_kwh"] <= d["j_kwh"] * (1 + 1e-9)
    names = {p.name for p in (tmp_path / "o").iterdir()}
    assert {"u_opt.csv", "fig4_8_sqp_vs_table.png"} <= names
    r = opener_process("optimize", "--cycle", "ftp75", "--from", "690", "--to", "720", "--init", "50,40,40,60,50",
                       "--json", "--no-figures", "--out", str(tmp_path / "p"))
    d = json.loads(r.stdout)
    assert r.returncode == 0 and "blind_kwh" in d and "thermal_kwh" in d and d["steps"] == 30


@pytest.mark.parametrize("args,message", [
    (["--cycle", "nedc", "--to", "5000"], "outside nedc"),
    (["--cycle", "nedc", "--to", "50", "--init", "1,2"], "expected Tf_stat,Tr_stat,T_cool,Tf_rot,Tr_rot"),
    (["--scenario", "mars"], "--scenario mars: unknown"),
    (["--cycle", "nowhere", "--to", "10"], "nowhere"),
    (["--cycle", "nedc"], "--to S"),
])
def test_bad_optimize_input_is_one_line(args, message, one_line_error, opener):
    one_line_error(opener("optimize", *args), message)


# -- the observer's validation ------------------------------------------------------------------
def test_the_fit_recovers_known_parameters_from_data_they_made(cal):
    p0 = cal.ecu.observer
    rng = np.random.default_rng(0)
    n = 120000   # 20 min at 10 ms
    w = np.abs(np.convolve(rng.normal(0, 400, n), np.ones(500) / 500, "same"))
    m = np.convolve(rng.normal(0, 120, n), np.ones(300) / 300, "same")
    run = ov.ValidationRun("synthetic", "nedc", 10.0, (30, 50, 30, 40, 40))
    true = dataclasses.replace(p0, alpha_per_s=0.005, beta_c_per_ws=8e-6, gamma_per_s=0.01, delta_per_s=0.004)
    z = np.zeros(n)
    tr = ov.Trace(run, np.arange(n) * 0.01, m, 0.6 * m, w, w, z + 360, z + 30, z + 50, z + 40, z + 40, z + 30)
    est_f, est_r = ov.open_loop(true, tr)
    tr = dataclasses.replace(tr, t_stat_f=est_f, t_stat_r=est_r)
    fitted, _info = ov.fit([tr], p0, stride=100)
    for k in ("alpha_per_s", "beta_c_per_ws", "gamma_per_s", "delta_per_s"):
        assert getattr(fitted, k) == pytest.approx(getattr(true, k), rel=0.05), k
    r = ov.evaluate(tr, fitted, "fitted")
    assert r.t_err_max_k < 1.0


def test_thermal_design_runs_over_can_with_opener_run(tmp_path, opener_process):
    r = opener_process("run", "--no-reference", "--cycle", "nedc", "--duration", "15", "--strategy", "THERMAL", "--embedded", "--json",
                       "--log", str(tmp_path / "t.mcap"))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["strategy"] == "THERMAL" and d["recorded_frames"] > 1000 and (tmp_path / "t.mcap").stat().st_size > 0
