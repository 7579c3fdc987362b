"""opener study: the chapter-3 calibration study as one command."""

import csv
import json

import pytest

from vehicle_sim.bench.studies import chapter3 as study
from vehicle_sim.commands.options import expand_strategies
from vehicle_sim.plant.model import PlantOptions


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    cfg = study.StudyConfig(cycles=["nedc", "ftp75"], strategies=["BM2", "BM13", "BM9"], jobs=2, out=out,
                            duration_s=150.0)
    s = study.run(cfg, progress=False, log=lambda _: None)
    study.write(s)
    return s


def test_the_study_writes_tables_figures_and_a_report(small):
    names = {p.name for p in small.config.out.iterdir()}
    assert {"results.csv", "tables.md", "report.md", "appendix_b_nedc.csv", "appendix_b_ftp75.csv",
            "fig3_6_operating_points.png", "fig3_9_threshold_dsoc_imp.png", "fig3_10_threshold_switches.png",
            "fig3_7_time_dsoc_imp.png", "fig3_8_time_switches.png"} <= names
    rows = list(csv.DictReader((small.config.out / "results.csv").read_text().splitlines()))
    assert len(rows) == 2 * 4  # three designs and the BM5 reference on two cycles
    tables = (small.config.out / "tables.md").read_text()
    assert "Table 3.4: BM13" in tables and "drop of switches vs BM2" in tables
    report = (small.config.out / "report.md").read_text()
    assert "## Recommendation" in report and "BM13 against BM2" in report


@pytest.mark.parametrize("design", ["BM2", "BM13"])
def test_table_values_equal_opener_simulate(small, design, opener_process):
    p = opener_process("simulate", "--cycle", "ftp75", "--duration", "150", "--strategy", design, "--no-sync",
                       "--hold-temperatures", "60", "--no-reference", "--json")
    assert p.returncode == 0, p.stderr
    sim = json.loads(p.stdout)
    m = small.results[("ftp75", design)]
    assert m["dsoc_pct"] == pytest.approx(sim["dsoc_pct"], rel=1e-12)
    assert m["switches"] == sim["switches"] and m["min_dt_s"] == sim["min_dt_s"]


def test_the_same_seed_gives_the_same_numbers_another_seed_other_ones(tmp_path, small):
    def once(seed, out):
        cfg = study.StudyConfig(cycles=["ftp75"], strategies=["BM13"], jobs=1, out=out, duration_s=150.0, seed=seed)
        return study.run(cfg, progress=False, log=lambda _: None).results

    again = once(0, tmp_path / "a")
    for k in again:
        a, b = again[k], small.results[k]
        assert (a["dsoc_pct"], a["switches"], a["min_dt_s"]) == (b["dsoc_pct"], b["switches"], b["min_dt_s"])
    other = once(7, tmp_path / "b")
    assert other[("ftp75", "BM13")]["dsoc_pct"] != again[("ftp75", "BM13")]["dsoc_pct"]


def test_the_thesis_reference_reproduces_tables_3_2_to_3_4():
    th = study.load_thesis()
    assert len(th) == 100
    assert [th[(c, "BM1")]["switches"] for c in ("nedc", "ftp75", "artemis-urban", "artemis-rural",
                                                  "artemis-motorway130")] == [39, 273, 419, 458, 182]
    assert [th[(c, "BM13")]["switches"] for c in ("nedc", "ftp75", "artemis-urban", "artemis-rural",
                                                   "artemis-motorway130")] == [18, 64, 37, 49, 15]
    assert th[("nedc", "BM13")]["dsoc_imp_pct"] == pytest.approx(6.43, abs=0.005)


def _fake(results):
    cfg = study.StudyConfig(cycles=["a", "b"], strategies=sorted({d for _, d in results}),
                            options=PlantOptions(sync=False, hold_temperatures_c=60.0))
    return study.Study(cfg, results, {}, 0.0)


def test_the_recommendation_is_the_fewest_switches_within_the_energy_tolerance():
    def m(imp, sps, dt=2.0):
        return {"dsoc_imp_pct": imp, "switches_per_s": sps, "min_dt_s": dt}

    r = {}
    for c in ("a", "b"):
        r[(c, "BM2")] = m(5.0, 0.10, 0.025)
        r[(c, "BM13")] = m(4.7, 0.02)   # 0.3 pp worse, fewest switches
        r[(c, "BM14")] = m(4.9, 0.03)
        r[(c, "BM6")] = m(3.0, 0.01)    # fewer still, but costs 2 pp
    best, why = study.recommend(_fake(r))
    assert best == "BM13" and "BM13" in why
    for c in ("a", "b"):
        r[(c, "BM13")] = m(4.4, 0.02)  # now 0.6 pp worse: out
    assert study.recommend(_fake(r))[0] == "BM14"


def test_strategy_ranges():
    assert expand_strategies(["BM1", "BM13-BM15", "bm2"]) == ["BM1", "BM13", "BM14", "BM15", "BM2"]
    assert expand_strategies(["BM1-BM20"]) == [f"BM{i}" for i in range(1, 21)]


def test_bad_study_input_is_one_line(tmp_path, one_line_error, opener):
    one_line_error(opener("study", "--cycles", "nope", "--out", str(tmp_path)), "unknown cycle 'nope'")
    one_line_error(opener("study", "--strategies", "BM99", "--out", str(tmp_path)), "unknown strategy 'BM99'")
    one_line_error(opener("study", "--jobs", "0", "--out", str(tmp_path)), "--jobs")


def test_an_alpha_beta_sweep_runs_each_grid_point_and_maps_it(tmp_path):
    from vehicle_sim.bench.studies.designs import sweep_name

    cfg = study.StudyConfig(cycles=["ftp75"], strategies=["BM2", "BM13"], jobs=2, out=tmp_path, duration_s=150.0,
                            alphas=(0.0, 40.0), betas=(10.0,))
    s = study.run(cfg, progress=False, log=lambda _: None)
    study.write(s)
    assert (tmp_path / "sweep_alpha_beta.png").stat().st_size > 10_000
    # the grid point (40, 10) is BM13's design: the same numbers
    a, b = s.results[("ftp75", sweep_name(40, 10))], s.results[("ftp75", "BM13")]
    assert (a["dsoc_pct"], a["switches"]) == (b["dsoc_pct"], b["switches"])
    grid = study.sweep_table(s, "switches_per_s")
    assert grid.shape == (2, 1) and grid[1, 0] <= grid[0, 0]  # a wider band switches less


def test_sweep_grid_arguments():
    from dbc.common.errors import UsageError
    from vehicle_sim.commands.options import grid_arg

    assert grid_arg("--alpha", "0:40:10") == (0.0, 10.0, 20.0, 30.0, 40.0)
    assert grid_arg("--beta", "2,10") == (2.0, 10.0)
    for bad in ("0:40:0", "40:0:5", "a:b:c", "-5,3"):
        with pytest.raises(UsageError):
            grid_arg("--alpha", bad)


@pytest.fixture(scope="module")
def predictive(tmp_path_factory):
    out = tmp_path_factory.mktemp("study33")
    cfg = study.StudyConfig(cycles=["ftp75", "artemis-urban"], strategies=["BM2", "BM13", "PRED4", "PERFECT4"],
                            options=PlantOptions(sync=True, hold_temperatures_c=60.0), jobs=2, out=out,
                            duration_s=200.0, held_out_predictor=False)
    s = study.run(cfg, progress=False, log=lambda _: None)
    study.write(s)
    return s


def test_the_chapter_3_3_outputs(predictive):
    out = predictive.config.out
    names = {p.name for p in out.iterdir()}
    assert {"prediction_tables.md", "fig3_19_prediction_interval.png", "fig3_18_sync_closeup.png"} <= names
    text = (out / "prediction_tables.md").read_text()
    assert "Table 3.7" in text and "Table 3.8" in text and "Predictive design (PRED4)" in text
    assert "Synchronisation effects and the switch predictor" in (out / "report.md").read_text()
    r = predictive.results
    for c in ("ftp75", "artemis-urban"):
        # the oracle avoids switches: fewer than following every request, and never sooner than N
        # apart unless one motor could not deliver the demand
        assert r[(c, "PERFECT4")]["switches"] < r[(c, "BM2")]["switches"]
        assert r[(c, "PRED4")]["switches"] < r[(c, "BM2")]["switches"]
        assert r[(c, "BM2")]["syncs"] > r[(c, "PERFECT4")]["syncs"] > 0


def test_predictive_table_values_equal_opener_simulate(predictive, opener_process):
    p = opener_process("simulate", "--cycle", "ftp75", "--duration", "200", "--strategy", "PRED4", "--sync",
                       "--hold-temperatures", "60", "--no-reference", "--json")
    assert p.returncode == 0, p.stderr
    sim = json.loads(p.stdout)
    m = predictive.results[("ftp75", "PRED4")]
    assert m["dsoc_pct"] == pytest.approx(sim["dsoc_pct"], rel=1e-12) and m["switches"] == sim["switches"]


def test_a_held_out_network_is_used_where_the_file_has_one():
    from firmware_py.core.calibration import load_calibration
    from vehicle_sim.bench.studies.designs import Job, _predict_for

    cal = load_calibration()
    opts = PlantOptions(sync=True, hold_temperatures_c=60.0)
    x = (30.0, 80.0, 2500.0, 0.0, 1.0, 5.0, 10.0)
    held = _predict_for(Job("ftp75", "PRED4", opts, held_out_predictor=True), cal)
    assert held(x, 0.0, True) == cal.predictors.network(4.0, "ftp75").delta_p(x)
    assert cal.predictors.network(4.0, "ftp75").delta_p(x) != cal.predictors.network(4.0).delta_p(x)
    assert _predict_for(Job("ftp75", "PRED4", opts, held_out_predictor=False), cal) is None  # the ECU's own
    assert _predict_for(Job("nedc", "PRED4", opts, held_out_predictor=True), cal) is None    # never held out
