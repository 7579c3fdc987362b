"""The switch predictor of §3.3: targets, data preparation, training, export, and the ECU's use of it."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import check_grad

from firmware_py.core.calibration import CalibrationError, Design, load_calibration
from firmware_py.core.predictor import FEATURES, Network, load_predictors, normalise, save_predictors
from firmware_py.core.split import SplitState, decide
from vehicle_sim.bench.studies.predictor_data import Trace, balance, change_steps, delta_p_targets, minmax, samples
from vehicle_sim.bench.studies.predictor_training import classification_rate, fit_network, forward, init_theta, mse_and_grad

T, F = True, False


# -- δ_p targets (eq. 3.8-3.11) -------------------------------------------------------------
def test_change_steps_are_the_first_step_in_the_new_mode():
    two = np.array([F, F, T, T, F, T])
    assert change_steps(two).tolist() == [2, 4, 5]


def test_delta_p_on_a_hand_made_trace():
    # one motor, a 3-step blip into two motors, back for 7 steps, then two motors for good
    two = np.array([F] * 10 + [T] * 3 + [F] * 7 + [T] * 20)
    steps = change_steps(two)
    assert steps.tolist() == [10, 13, 20]
    # N = 5: the blip at 10 holds 3 of 5 steps (alpha 3 > beta 2): the switch pays
    kept, y = delta_p_targets(two, steps, 5)
    assert kept.tolist() == [10, 13, 20] and y.tolist() == [1.0, 1.0, 1.0]
    # N = 8: the blip holds 3 of 8: the driver is back "collectively", do not switch
    kept, y = delta_p_targets(two, steps, 8)
    assert y.tolist() == [0.0, 1.0, 1.0]
    # N = 6: 3 of 6 is a tie, alpha > beta fails: not recommended
    assert delta_p_targets(two, steps, 6)[1].tolist()[0] == 0.0
    # a horizon past the end has no target: left out
    kept, _ = delta_p_targets(two, steps, 25)
    assert kept.tolist() == [10, 13]


def test_a_switch_down_counts_steps_in_the_one_motor_mode():
    two = np.array([T] * 5 + [F] * 2 + [T] * 6)
    kept, y = delta_p_targets(two, change_steps(two), 4)   # at 5: F F T T -> 2 of 4, tie: 0; at 7: all T: 1
    assert kept.tolist() == [5, 7] and y.tolist() == [0.0, 1.0]


def test_samples_carry_the_operating_point_and_its_differences_to_the_step_before():
    n = 40
    t = np.arange(n) * 0.01
    two = np.array([F] * 20 + [T] * 20)
    tr = Trace("x", 0, t, pedal=np.linspace(0, 39, n), torque=np.linspace(0, 78, n), speed=np.full(n, 1000.0),
               grade=np.full(n, 2.0), two=two)
    X, y = samples(tr, horizon_s=0.1)
    assert X.shape == (1, len(FEATURES)) and y.tolist() == [1.0]
    assert X[0].tolist() == pytest.approx([20.0, 40.0, 1000.0, 2.0, 1.0, 2.0, 0.0])


# -- balancing and normalisation ------------------------------------------------------------------
def test_balance_draws_both_classes_to_the_smaller_size():
    rng = np.random.default_rng(1)
    X = np.arange(100, dtype=float).reshape(50, 2)
    y = np.array([1.0] * 35 + [0.0] * 15)   # ~70 % "switch", as the thesis's data
    Xb, yb = balance(X, y, rng)
    assert len(yb) == 30 and yb.sum() == 15
    rows = {tuple(r) for r in X}
    assert all(tuple(r) in rows for r in Xb)           # drawn from the data, not made up
    assert len({tuple(r) for r in Xb}) == 30           # without replacement
    for r, t in zip(Xb, yb):                            # each row keeps its own target
        assert y[int(r[0]) // 2] == t
    Xc, yc = balance(X, y, np.random.default_rng(1))
    assert np.array_equal(Xb, Xc) and np.array_equal(yb, yc)


def test_min_max_normalisation_per_channel():
    X = np.array([[0.0, 10.0, 5.0], [50.0, 30.0, 5.0], [100.0, 20.0, 5.0]])
    lo, hi = minmax(X)
    Xn = normalise(X, lo, hi)
    assert Xn[:, 0].tolist() == [0.0, 0.5, 1.0] and Xn[:, 1].tolist() == [0.0, 1.0, 0.5]
    assert Xn[:, 2].tolist() == [0.0, 0.0, 0.0]        # a channel constant in training


# -- training ------------------------------------------------------------------------------------
def test_the_mse_gradient_is_exact():
    rng = np.random.default_rng(3)
    X = rng.uniform(0, 1, (40, 7))
    y = (rng.uniform(size=40) > 0.5).astype(float)
    theta = init_theta(rng, 7, 20)
    err = check_grad(lambda th: mse_and_grad(th, X, y, 20)[0], lambda th: mse_and_grad(th, X, y, 20)[1], theta)
    assert err < 1e-6 * max(1.0, float(np.linalg.norm(mse_and_grad(theta, X, y, 20)[1])))


def _toy(rng, n):
    X = rng.uniform([0, -200, 0, -5, -2, -10, -50], [100, 200, 9000, 5, 2, 10, 50], (n, 7))
    y = ((X[:, 0] > 40) ^ (X[:, 5] < -3)).astype(float)   # a pattern a 20-unit layer can learn
    return X, y


def test_training_learns_a_pattern_with_early_stopping_and_restarts():
    X, y = _toy(np.random.default_rng(0), 1200)
    Xt, yt = _toy(np.random.default_rng(1), 400)
    net, fit = fit_network(X, y, 4.0, "", np.random.default_rng(5), hidden=20, restarts=3)
    assert classification_rate(net, Xt, yt) > 0.85
    assert 0 < fit.best_iter <= len(fit.history)       # the kept weights are the validation minimum
    assert fit.val_mse == pytest.approx(min(v for _, v in fit.history))
    # the exported network computes what was trained (min-max with the training bounds)
    lo, hi = minmax(X)
    assert net.delta_p_batch(Xt[:5]) == pytest.approx(forward(fit.theta, normalise(Xt[:5], lo, hi), 20))
    net2, _ = fit_network(X, y, 4.0, "", np.random.default_rng(5), hidden=20, restarts=3)
    assert np.array_equal(net.w1, net2.w1) and net.b2 == net2.b2   # the same seed, the same weights


# -- the calibration file -------------------------------------------------------------------------
def _net(h=4.0, held=""):
    rng = np.random.default_rng(int(h))
    return Network(h, held, rng.normal(size=(20, 7)), rng.normal(size=20), rng.normal(size=20), 0.3,
                   np.zeros(7), np.full(7, 10.0))


def test_weights_round_trip_and_one_scalar_call_matches_the_batch(tmp_path):
    p = tmp_path / "p.npz"
    save_predictors(p, [_net(2.0), _net(4.0), _net(4.0, "ftp75")], {"seed": 1})
    ps = load_predictors(p)
    assert ps.horizons == [2.0, 4.0]
    x = np.linspace(-1, 12, 7)
    for key in ((2.0, ""), (4.0, ""), (4.0, "ftp75")):
        a, b = ps.networks[key], _net(*key)
        assert a.delta_p(x) == pytest.approx(b.delta_p_batch(x[None, :])[0], rel=1e-12)
    with pytest.raises(CalibrationError, match="no network for horizon 6 s"):
        ps.network(6.0)


@pytest.mark.parametrize("breakage,message", [
    ("notzip", "not a readable predictor file"),
    ("missing", "missing array 'h4.w2'"),
    ("shape", "array shapes do not form a 7-input network"),
    ("nan", "expected finite numbers"),
])
def test_a_malformed_predictor_file_is_a_one_line_calibration_error(tmp_path, breakage, message, one_line_error, opener):
    p = tmp_path / "bad.npz"
    if breakage == "notzip":
        p.write_bytes(b"not a zip")
    else:
        save_predictors(p, [_net()], {})
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        if breakage == "missing":
            del arrays["h4.w2"]
        elif breakage == "shape":
            arrays["h4.w1"] = arrays["h4.w1"][:, :5]
        else:
            arrays["h4.b1"] = arrays["h4.b1"] * np.nan
        np.savez(p, **arrays)
    with pytest.raises(CalibrationError, match=message) as e:
        load_predictors(p)
    assert "\n" not in str(e.value)
    r = opener("simulate", "--cycle", "nedc", "--duration", "5", "--strategy", "PRED4", "--predictor", str(p))
    one_line_error(r, message)


# -- the ECU's predictive decision ----------------------------------------------------------------
@pytest.fixture(scope="module")
def cal():
    return load_calibration()


def _run(cal, torques, predict, horizon=0.5, single_limit=math.inf):
    d = Design("P", "predictive", horizon_s=horizon)
    st = SplitState()
    calls, out = [], []

    def pred(x, now, to_two):
        calls.append((round(now, 2), to_two, x))
        return predict(now)

    for k, m in enumerate(torques):
        u, st = decide(d, cal.motor_map, st, m, 2000.0, 360.0, 60.0, 60.0, k * 0.01, single_limit=single_limit,
                       pedal=m / 4.0, grade=1.0, predict=pred)
        out.append(u)
    return out, calls, st


def test_a_change_predicted_to_come_back_is_suppressed_for_the_horizon(cal):
    from firmware_py.core.split import threshold_torque

    hi = threshold_torque(cal.motor_map, 2000.0) + 20.0
    torques = [10.0] * 5 + [hi] * 100                 # one request to two motors, held for a second
    out, calls, st = _run(cal, torques, lambda now: 0.0, horizon=0.5)
    # the first request at 0.05 s is refused; its decision stands until 0.55 s, then asked again
    assert [c[0] for c in calls] == [0.05, 0.55]
    assert all(u == 0.0 for u in out) and st.suppressed == 2 and st.switches == 0
    # the features are the operating point and its step differences (fig. 3.16)
    x = calls[0][2]
    assert x[0] == pytest.approx(hi / 4) and x[1] == pytest.approx(hi) and x[2] == 2000.0 and x[3] == 1.0
    assert x[4] == pytest.approx((hi - 10.0) / 4) and x[5] == pytest.approx(hi - 10.0) and x[6] == 0.0


def test_a_change_predicted_to_last_switches_and_holds_for_the_horizon(cal):
    from firmware_py.core.split import threshold_torque

    hi = threshold_torque(cal.motor_map, 2000.0) + 20.0
    torques = [10.0] * 5 + [hi] * 10 + [10.0] * 60    # back down after 0.1 s
    out, calls, st = _run(cal, torques, lambda now: 1.0, horizon=0.4)
    assert out[5] == 0.5 and out[14] == 0.5
    first_down = out.index(0.0, 5)
    assert first_down == 45                            # not before the 0.4 s the prediction was about
    assert st.switches == 2 and [c[1] for c in calls] == [True, False]


def test_feasibility_overrides_the_prediction(cal):
    out, _, _ = _run(cal, [10.0] * 3 + [150.0] * 5, lambda now: 0.0, single_limit=120.0)
    assert out[3:] == [0.5] * 5


def test_a_predictive_design_without_weights_is_a_one_line_error(tmp_path):
    from firmware_py.core.calibration import Calibration
    from firmware_py.core.energy_manager import EnergyManager

    c = load_calibration()
    with pytest.raises(CalibrationError, match="needs the switch predictor's weights"):
        EnergyManager(Calibration(c.ecu, c.motor_map, None), "PRED4")


def test_the_ecu_never_imports_a_training_library():
    code = (
        "import sys\n"
        "from firmware_py.core.calibration import load_calibration\n"
        "from firmware_py.core.energy_manager import EnergyManager\n"
        "from firmware_py.core.signals import Inputs\n"
        "import firmware_py.__main__, firmware_py.runtime\n"
        "em = EnergyManager(load_calibration(), 'PRED4')\n"
        "for k in range(300):\n"
        "    em.step(Inputs(accel_pedal_pct=(k % 50) * 2.0, rear_speed_rpm=2000.0, front_speed_rpm=2000.0,"
        " battery_voltage_v=360.0, clutch_state=3), k * 0.01)\n"
        "assert em.split.predictions > 0, em.split\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'sklearn', 'torch', 'tensorflow',"
        " 'vehicle_sim'))\n"
        "print(bad)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]"


# -- the command --------------------------------------------------------------------------------
def test_train_predictor_regenerates_everything_and_the_same_seed_the_same_weights(tmp_path, opener_process):
    def once(out, seed):
        # Three seeds: plant 1.1.0's BM2 switches less on these 300 s than 1.0.0's, and two
        # seeds left 8 samples of the smaller class for the network trained without FTP-75.
        r = opener_process("train-predictor", "--cycles", "ftp75", "artemis-urban", "--seeds", "0,1,2", "--duration", "300",
                           "--horizons", "2", "--restarts", "2", "--seed", str(seed), "--out", str(out), "--jobs", "2")
        assert r.returncode == 0, r.stderr
        return r

    r = once(tmp_path / "a", 0)
    assert "Correct prediction" in r.stdout and "N = 2 s, balanced test set" in r.stdout
    names = {p.name for p in (tmp_path / "a").iterdir()}
    assert {"predictor.npz", "dataset.csv", "table_3_5.md", "fig3_17_training.png", "training.json"} <= names
    ps = load_predictors(tmp_path / "a" / "predictor.npz")
    assert set(ps.networks) == {(2.0, ""), (2.0, "ftp75"), (2.0, "artemis-urban")}
    meta = json.loads((tmp_path / "a" / "training.json").read_text())
    assert meta["seed"] == 0 and meta["cycles"] == ["ftp75", "artemis-urban"]
    once(tmp_path / "b", 0)
    other = load_predictors(tmp_path / "b" / "predictor.npz")
    for k, net in ps.networks.items():
        assert np.array_equal(net.w1, other.networks[k].w1) and net.b2 == other.networks[k].b2
    lines = (tmp_path / "a" / "dataset.csv").read_text().splitlines()
    assert lines[0].startswith("cycle,seed,step,t_s,to_two_motors,accel_pedal_pct")
    assert len(lines) > 20


@pytest.mark.parametrize("args,message", [
    (["--horizons", "0,4"], "--horizons must be > 0 and at most 60 s, got '0' (in '0,4')"),
    (["--cycles", "ftp75"], "leave-one-cycle-out needs at least two cycles"),
    (["--cycles", "ftp75", "nowhere"], "nowhere"),
    (["--seeds", "a"], "--seeds must be a whole number in 0..4294967295, got 'a'"),
])
def test_bad_train_predictor_input_is_one_line(args, message, one_line_error, opener):
    one_line_error(opener("train-predictor", *args), message)


def test_too_little_data_ends_with_one_error_line_after_the_progress_line(tmp_path, opener):
    r = opener("train-predictor", "--cycles", "nedc", "hwfet", "--seeds", "0", "--duration", "15",
               "--horizons", "2", "--out", str(tmp_path))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("opener train-predictor: error: N = 2 s: only") and "smaller class" in last
