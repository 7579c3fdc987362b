"""opener study --preset sync-sensitivity: the grid of synchronisation time and cost."""

import csv
import json

import pytest

from vehicle_sim.bench.studies import sync_sensitivity as sens
from vehicle_sim.plant.parameters import DEFAULT_PARAMS, load_params


def test_a_grid_point_is_the_shipped_file_with_its_engage_time_and_sync_power(tmp_path):
    path = sens.point_params(DEFAULT_PARAMS, 1.5, 4000.0, tmp_path)
    new, old = load_params(path), load_params()
    assert new.clutch.engage_time_s == pytest.approx(1.5 - old.clutch.sync_settle_time_s, rel=1e-12)
    assert new.clutch.sync_power_w == 4000.0
    assert new.clutch.sync_settle_time_s == old.clutch.sync_settle_time_s
    assert (new.vehicle, new.pmsm, new.battery, new.thermal) == (old.vehicle, old.pmsm, old.battery, old.thermal)
    with pytest.raises(ValueError, match="settle time"):
        sens.point_params(DEFAULT_PARAMS, old.clutch.sync_settle_time_s, 0.0, tmp_path)


@pytest.fixture(scope="module")
def small(tmp_path_factory, opener_process):
    out = tmp_path_factory.mktemp("sens")
    p = opener_process("study", "--preset", "sync-sensitivity", "--cycles", "ftp75", "--to-torque", "0.45",
                       "--sync-power", "0", "5000", "--duration", "60", "--jobs", "2", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    return out, json.loads(p.stdout)


@pytest.mark.slow
def test_the_study_writes_its_table_figure_and_csv(small):
    out, res = small
    assert {f.rsplit("/", 1)[-1] for f in res["files"]} == {"sync_sensitivity.csv", "sync_sensitivity.md",
                                                             "fig_sync_sensitivity.png"}
    rows = list(csv.DictReader((out / "sync_sensitivity.csv").read_text().splitlines()))
    # 2 points x (5 designs on the cycle + 3 designs x 3 drivers on course 2)
    assert len(rows) == 2 * (5 + 9)
    table = (out / "sync_sensitivity.md").read_text()
    assert "| 0.45 | 0 |" in table and "| 0.45 | 5 |" in table and "course 2 BM13" in table


@pytest.mark.slow
def test_the_shipped_point_is_opener_simulate_and_the_cost_is_paid(small, opener_process):
    _, res = small
    runs = {(r["sync_power_w"], r["drive"], r["design"], r["driver_seed"]): r for r in res["runs"]}
    p = opener_process("simulate", "--cycle", "ftp75", "--duration", "60", "--strategy", "BM2", "--sync",
                       "--hold-temperatures", "60", "--no-reference", "--json", "--no-progress")
    assert p.returncode == 0, p.stderr
    sim = json.loads(p.stdout)
    free, costly = runs[(0.0, "ftp75", "BM2", None)], runs[(5000.0, "ftp75", "BM2", None)]
    assert free["dsoc_pct"] == pytest.approx(sim["dsoc_pct"], rel=1e-12) and free["switches"] == sim["switches"]
    # 5 kW while synchronising and engaging: 0.63 Wh more for a whole one (0.45 s), less for one
    # BM2 withdraws before the teeth are in (it chatters), more for a long spin-up.
    assert costly["syncs"] > 3
    per_sync = 1000 * (costly["sync_kwh"] / costly["syncs"] - free["sync_kwh"] / free["syncs"])
    assert 0.3 < per_sync < 1.5
    assert costly["dsoc_pct"] > free["dsoc_pct"]


@pytest.mark.parametrize("args,says", [
    (["--strategies", "BM2"], "--strategies does not apply"),
    (["--to-torque", "0.05"], "above the settle time"),
    (["--sync-power", "-1"], "--sync-power"),
])
def test_refusals_in_one_line(opener_process, tmp_path, args, says):
    p = opener_process("study", "--preset", "sync-sensitivity", *args, "--out", str(tmp_path / "o"))
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and says in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()


def test_grid_flags_belong_to_the_preset(opener_process, tmp_path):
    p = opener_process("study", "--sync-power", "0", "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "belong to --preset sync-sensitivity" in p.stderr
