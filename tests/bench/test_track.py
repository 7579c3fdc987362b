"""Chapter 5: courses, the course driver, `opener track` and the distance-based analysis."""

import json
from pathlib import Path

import numpy as np
import pytest

from dbc.codec import default_codec
from vehicle_sim.bench.logs.mcap_writer import McapLog
from vehicle_sim.bench.studies import track_analysis as ta
from vehicle_sim.driving.courses import CourseError, CourseRun, TrackVariation, get_course, load_course_file, speed_plan

SHORT_COURSE = """
name = "short"
description = "a 300 m test course"
straight_limit_kmh = 60.0
lateral_accel_ms2 = 4.0
accel_ms2 = 2.0
decel_ms2 = 2.0
[[segment]]
length_m = 100
[[segment]]
radius_m = 30
angle_deg = 90
grade_pct = 3.0
[[segment]]
length_m = 150
grade_pct = -2.0
"""


@pytest.fixture
def short_course(tmp_path):
    p = tmp_path / "short.toml"
    p.write_text(SHORT_COURSE)
    return p


# -- courses and the driver ----------------------------------------------------------------
def test_the_shipped_courses_match_chapter_5(root):
    try:
        import tomllib
    except ModuleNotFoundError:
        import tomli as tomllib

    c1, c2 = get_course("1"), get_course("2")
    # Course 1: every curve between 54 and 100 m; the blended (clothoid-like) ends never tighter.
    radii = [seg["radius_m"] for seg in tomllib.loads((root / "vehicle_sim/data/courses/course1.toml").read_text())["segment"]
             if "radius_m" in seg]
    assert min(radii) == 54 and max(radii) == 100
    assert c1.min_radius_m == pytest.approx(54.0)
    # Course 2: much tighter curves, and a mountain pass of climbs and descents.
    assert c2.min_radius_m < 20.0
    assert c2.grade_pct.max() >= 6.0 and c2.grade_pct.min() <= -6.0
    assert c2.elevation_m().max() > 25.0
    assert 1000 < c1.length_m < c2.length_m


def test_the_plan_respects_the_drivers_limits():
    c = get_course("2")
    lim = c.limits
    v = speed_plan(c)
    assert v[0] == 0.0 and v[-1] == 0.0
    with np.errstate(divide="ignore"):
        v_curve = np.sqrt(lim.lateral_accel_ms2 / np.abs(c.curvature))
    assert np.all(v <= np.minimum(v_curve, lim.straight_limit_kmh / 3.6) + 1e-9)
    dv2 = np.diff(v * v) / 2.0   # = a per metre of DS = 1 m
    assert dv2.max() <= lim.accel_ms2 + 1e-9 and dv2.min() >= -lim.decel_ms2 - 1e-9


def test_driver_variation_is_seeded():
    c = get_course("1")
    a, b, other = (TrackVariation(seed=s).realise(c) for s in (4, 4, 5))
    assert np.array_equal(a.v_plan, b.v_plan) and a.start_delay_s == b.start_delay_s
    assert not np.allclose(a.v_plan, other.v_plan)
    nominal = TrackVariation.none().realise(c)
    assert np.array_equal(nominal.v_plan, speed_plan(c)) and nominal.start_delay_s == 0.0


def test_a_course_is_driven_to_its_end_and_the_car_stops_there(params, short_course):
    from firmware_py.core.calibration import load_calibration
    from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
    from vehicle_sim.loop.runner import run_offline
    from vehicle_sim.plant.model import PlantOptions

    run = CourseRun(load_course_file(short_course), TrackVariation(seed=2))
    res = run_offline(run, ecu_factory(load_calibration(), "BM13"), params, PlantOptions(sync=True))
    m, s = res.metrics, res.series
    assert m["course_completed"] is True
    assert abs(res.final_state.x - run.course.length_m) < 3.0 and res.final_state.v < 0.15
    moving = s["v_ref"] > 0
    assert np.sqrt(np.mean((s["v_ref"] - s["v"])[moving] ** 2)) * 3.6 < 2.0   # it follows its plan
    # The late start: the car stands until the driver sets off.
    delay = run.plan.start_delay_s
    assert np.all(s["v"][s["t"] < delay - 0.02] == 0.0)
    assert m["duration_s"] == pytest.approx(s["t"][-1], abs=0.011)


def test_course_errors_are_one_line(tmp_path, one_line_error, opener):
    one_line_error(opener("simulate", "--course", "7", "--strategy", "BM13"), "unknown course '7'")
    bad = tmp_path / "bad.toml"
    bad.write_text("straight_limit_kmh = 60\nlateral_accel_ms2 = 4\naccel_ms2 = 2\ndecel_ms2 = 2\n"
                   "[[segment]]\nradius_m = 2\nangle_deg = 90\n")
    one_line_error(opener("simulate", "--course-file", str(bad), "--strategy", "BM13"),
                   "segment 1", "radius_m = 2 is outside")
    with pytest.raises(CourseError, match="not a TOML"):
        (tmp_path / "x.toml").write_text("[[segment]\n")
        load_course_file(tmp_path / "x.toml")


# -- hand-made logs ----------------------------------------------------------------------
def write_log(path, t, v_kmh, volts, amps, u_f, drop=(), metadata=None, ticks=False, skip=(), corrupt=()):
    """A log as a recorder would write it: the frames, encoded with the DBC, at times t."""
    codec = default_codec()
    log = McapLog(path, codec, metadata=metadata or {})
    dyn, bms, em, sync = codec["VEH_Dynamics"], codec["BMS_Status"], codec["EM_Status"], codec["SIM_Sync"]
    for k, tk in enumerate(t):
        if k in skip:
            continue   # a recorder that lost these ticks
        ns = int(round(tk * 1e9))
        if ticks:
            log.frame(ns, sync.frame_id, sync.encode({"tick": k, "sync_flags": 0}, k & 0xF))
        log.frame(ns, dyn.frame_id, dyn.encode({"vehicle_speed_kmh": v_kmh[k], "road_grade_pct": 0, "ambient_c": 20}, k & 0xF))
        if "BMS_Status" not in drop:
            data = bms.encode({"battery_voltage_v": volts[k], "battery_current_a": amps[k], "battery_soc_pct": 80}, k & 0xF)
            if k in corrupt:   # a bit flipped on the wire: its CRC no longer checks
                data = bytes([data[0], data[1], data[2], data[3] ^ 0x40]) + data[4:]
            log.frame(ns, bms.frame_id, data)
        log.frame(ns, em.frame_id, em.encode({"u_f": u_f[k], "ecu_mode": 1}, k & 0xF))
    log.close()
    return path


def test_distance_resampling_of_a_hand_made_log(tmp_path):
    # 1 s standing, then a constant 1 m/s² for 10 s, then standing: at distance s the
    # car has driven t = 1 + √(2 s); 300 V x 50 A from t = 1 s on (15 kW).
    t = np.arange(0, 12.0 + 1e-9, 0.01)
    a = 1.0
    v = np.where(t < 1.0, 0.0, np.minimum((t - 1.0) * a, 10.0))
    v = np.where(t > 11.0, 0.0, v)
    amps = np.where(t >= 1.0, 50.0, 0.0)
    log = write_log(tmp_path / "hand.mcap", t, v * 3.6, np.full(t.size, 300.0), amps, np.zeros(t.size),
                    metadata={"strategy": "BM5", "course": "hand"})
    run = ta.read_run(log, default_codec())
    assert run.label == "BM5" and run.course == "hand" and run.time_source == "log"
    s = np.arange(0.0, 45.0, 0.5)
    d = ta.time_to_distance(run, s)
    # Held samples lag by up to one step (10 ms), hence the tolerances.
    assert np.allclose(d.t_at[1:], 1.0 + np.sqrt(2 * s[1:] / a), atol=0.02)
    assert np.allclose(d.v_at, np.sqrt(2 * a * s), atol=0.02)
    assert np.allclose(d.e_at - d.e_at[0], 15e3 * (d.t_at - d.t_at[0]), rtol=0.002, atol=200)
    assert run.energy_kwh == pytest.approx(15e3 * 11.0 / 3.6e6, rel=1e-3)


def test_lockstep_ticks_are_the_time_base_when_the_log_has_them(tmp_path):
    # The recorder's clock runs 3x slow (a slow guest); the ticks are the truth.
    n = 500
    t_log = np.arange(n) * 0.03
    v = np.full(n, 36.0)
    log = write_log(tmp_path / "ticks.mcap", t_log, v, np.full(n, 300.0), np.full(n, 10.0), np.zeros(n), ticks=True)
    run = ta.read_run(log, default_codec())
    assert run.time_source == "sim"
    assert run.t[-1] == pytest.approx((n - 1) * 0.01, abs=0.011)
    assert run.x[-1] == pytest.approx(10.0 * (n - 1) * 0.01, rel=0.01)
    assert ta.read_run(log, default_codec(), time_source="log").t[-1] == pytest.approx(t_log[-1], abs=0.011)
    # Ticks the recorder lost are counted and said; the values are held across them.
    gappy = write_log(tmp_path / "gap.mcap", t_log, v, np.full(n, 300.0), np.full(n, 10.0), np.zeros(n), ticks=True,
                      skip=set(range(200, 248)))
    said = []
    run = ta.read_run(gappy, default_codec(), warn=said.append)
    assert run.missing_ticks == 48 and "48 lock-step ticks missing" in said[0] and "0.48 s at 2.48 s" in said[0]
    assert run.energy_kwh == pytest.approx(3000.0 * n * 0.01 / 3.6e6, rel=1e-3)   # n steps of 10 ms


def test_corrupted_frames_are_skipped_and_counted(tmp_path):
    n = 400
    t = np.arange(n) * 0.01
    amps = np.full(n, 20.0)
    amps[100:110] = 900.0     # what the corrupted frames would claim, were they believed
    log = write_log(tmp_path / "bad.mcap", t, np.full(n, 36.0), np.full(n, 300.0), amps, np.zeros(n),
                    corrupt=set(range(100, 110)))
    run = ta.read_run(log, default_codec())
    assert run.rejected_frames == 10
    assert run.energy_kwh == pytest.approx(300.0 * 20.0 * n * 0.01 / 3.6e6, rel=1e-3)


def synthetic_runs(n=9, outlier=4, section=(400.0, 600.0), seed=0):
    """n runs of one speed profile with small run-to-run noise; run ``outlier`` is 25 %
    slower over ``section``."""
    rng = np.random.default_rng(seed)
    runs = []
    for i in range(n):
        s = np.arange(0.0, 1000.0, 0.05)
        v_of_s = 15.0 + 5.0 * np.sin(s / 80.0) + rng.normal(0, 0.2) + 0.1 * np.sin(s / 30.0 + i)
        v_of_s[:40] = np.linspace(0.5, v_of_s[40], 40)
        if i == outlier:
            v_of_s = np.where((s > section[0]) & (s < section[1]), 0.75 * v_of_s, v_of_s)
        # Drive it: time per metre = 1/v; then on the 10 ms grid.
        t_of_s = np.concatenate([[0.0], np.cumsum(0.05 / v_of_s[:-1])])
        t = np.arange(0.0, t_of_s[-1], 0.01)
        v = np.interp(t, t_of_s, v_of_s)
        p = 2000.0 * v + 500.0 * (i % 3)        # a strategy-dependent offset
        x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.01)])
        label = ("BM5", "BM2", "BM13")[i % 3]
        runs.append(ta.RunLog(Path(f"run{i}.mcap"), label, "synthetic", t, v, p, x, np.array([]), "sim"))
    return runs


def test_the_corridor_excludes_a_planted_outlier_and_substitutes_the_mean():
    runs = synthetic_runs()
    a = ta.analyse(runs, step_m=0.5)
    bad = a.excluded[4]
    s_mid = a.s[:-1][bad]
    # The slow section is found; nothing far from it is excluded (but for a few points in the
    # first metres, where all runs crawl and σ is tiny); the other runs are (almost) clean.
    assert bad.sum() * 0.5 > 150.0
    assert s_mid[s_mid > 5.0].min() > 380.0 and s_mid.max() < 620.0
    assert max(a.rows[i].excluded_m for i in range(9) if i != 4) < 20.0
    # Excluded intervals carry the mean of the same strategy's runs that stayed inside.
    same = [i for i in range(9) if runs[i].label == runs[4].label and i != 4]
    j = np.nonzero(bad)[0][len(np.nonzero(bad)[0]) // 2]
    ok = [i for i in same if not a.excluded[i, j]]
    assert a.de[4, j] == pytest.approx(np.mean([a.de[i, j] for i in ok]))
    assert a.dt[4, j] == pytest.approx(np.mean([a.dt[i, j] for i in ok]))
    # The slow run took longer as driven; after substitution it does not.
    raw, fixed = a.rows[4].duration_raw_s, a.rows[4].duration_s
    others = np.mean([a.rows[i].duration_s for i in same])
    assert raw > others + 2.0 and abs(fixed - others) < 1.0


def test_with_few_runs_nothing_can_leave_a_2_sigma_corridor():
    # (n-1)/√n < 2 for n < 6: the thesis's method needs its nine runs per course.
    a = ta.analyse(synthetic_runs(n=3, outlier=1), step_m=0.5)
    assert not a.excluded.any()


def test_nothing_excluded_energy_equals_the_time_domain_energy():
    runs = synthetic_runs(n=3)
    a = ta.analyse(runs, step_m=0.5)
    for r, row in zip(runs, a.rows):
        assert row.energy_kwh == pytest.approx(r.energy_kwh, rel=1e-3)
        assert row.energy_kwh == pytest.approx(row.energy_raw_kwh, rel=1e-12)


# -- on the rig's own logs ----------------------------------------------------------------
@pytest.fixture(scope="module")
def track_logs(tmp_path_factory, opener_process):
    d = tmp_path_factory.mktemp("track")
    course = d / "short.toml"
    course.write_text(SHORT_COURSE)
    p = opener_process("track", "--course-file", str(course), "--strategy", "BM13", "--runs", "2", "--seed", "3",
                       "--embedded", "--log-dir", str(d), "--json", timeout=600)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout), d


def test_track_records_one_log_per_run_with_its_driver(track_logs):
    from vehicle_sim.bench.logs.mcap_reader import read_metadata

    reps, _ = track_logs
    assert [r["run"] for r in reps] == [1, 2] and [r["driver_seed"] for r in reps] == [3, 4]
    for r in reps:
        assert r["course_completed"] and r["recording_error"] is None
        meta = read_metadata(r["log"])
        assert meta["course"] == "short" and meta["strategy"] == "BM13" and meta["mode"] == "lockstep"
        assert meta["driver_seed"] == str(r["driver_seed"])
    assert reps[0]["duration_s"] != reps[1]["duration_s"]   # two drivers, two runs


def test_analyze_on_rig_logs_matches_the_plants_energy(track_logs, tmp_path, opener_process):
    """Nothing excluded (two runs): the energy from the logged CAN signals is the plant's
    own battery-terminal energy within 0.1 %."""
    reps, _ = track_logs
    out = tmp_path / "an"
    p = opener_process("analyze", *[r["log"] for r in reps], "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert len(res) == 1 and res[0]["course"] == "short"
    for rep, row in zip(reps, res[0]["runs"]):
        assert row["excluded_m"] == 0 and row["time_source"] == "sim"
        assert row["energy_kwh"] == pytest.approx(rep["energy_kwh"], rel=1e-3)
        assert row["switches"] == rep["switches"]
    for f in ("short_table.md", "short_runs.csv", "short_fig5_2_speed_corridor.png", "short_fig5_5_energy_distance.png"):
        assert (out / f).stat().st_size > 0


def test_a_log_without_the_signals_names_them(tmp_path, one_line_error, opener):
    n = 200
    t = np.arange(n) * 0.01
    log = write_log(tmp_path / "nobms.mcap", t, np.full(n, 30.0), np.zeros(n), np.zeros(n), np.zeros(n),
                    drop=("BMS_Status",))
    p = opener("analyze", str(log), "--out", str(tmp_path / "o"))
    one_line_error(p, "missing signals BMS_Status.battery_voltage_v, BMS_Status.battery_current_a")
    assert p.returncode == 2  # refused input
    p = opener("analyze", str(log), "--signal", "speed=VEH_Dynamics.no_such_signal")
    one_line_error(p, "the DBC has no VEH_Dynamics.no_such_signal")


def test_a_truncated_log_is_used_up_to_where_it_ends(track_logs, tmp_path, one_line_error, opener_process, opener):
    reps, _ = track_logs
    data = Path(reps[0]["log"]).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    p = opener_process("analyze", str(cut), reps[1]["log"], "--out", str(tmp_path / "o"), "--json")
    assert p.returncode == 0, p.stderr
    assert "truncated log" in p.stderr and "Traceback" not in p.stderr
    res = json.loads(p.stdout)[0]
    row = next(r for r in res["runs"] if r["path"].endswith("cut.mcap"))
    assert row["truncated"]
    # The comparison covers what both runs drove.
    assert res["length_m"] < 300.0 * 0.9
    assert any("ends after" in n for n in res["notes"])
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a log")
    one_line_error(opener("analyze", str(garbage)), "not an MCAP file")


def test_track_needs_a_known_strategy_and_course(one_line_error, opener):
    one_line_error(opener("track", "--course", "3", "--strategy", "BM13", "--embedded"), "unknown course")
    one_line_error(opener("track", "--course", "1", "--strategy", "BM99", "--embedded"), "BM99")
