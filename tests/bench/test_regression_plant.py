"""Regression: the physical plant's figures as it reached them last time (docs/plant.md).

These tests catch change, not error. Every figure asserted here is what the physical set-up
gave when docs/study/results.csv and docs/plant.md were last regenerated, copied from there,
and asserted tightly on purpose: a change of the plant that moves one must say so in those
documents and update the snapshot. None of them says the plant agrees with the thesis - several
record that it does not (front only against rear only, the optimal split's gain on the Artemis
cycles). Agreement with the thesis, on its own set-up, is tested in tests/validation/.

The appendix-B orderings come from the shipped study (docs/study/results.csv, 100 full
runs, 9-35 min here); a fresh run of three of its rows shows the table is this code's.
"""

import json

import pytest

from vehicle_sim.bench.offline import performance
from vehicle_sim.bench.offline.validation import (
    HELD_OUT_CYCLES,
    orderings,
    read_study,
    single_motor,
    validate_cycles,
)
from vehicle_sim.driving.cycles import BUILTIN

# Kendall τ-b, the physical set-up's ordering against the thesis's, of the 19 designs other than BM5
# (snapshot of docs/study/results.csv; the thesis set-up's are validated in tests/validation/).
TAU = {  # cycle: (by ΔSOC_imp, by switches)
    "nedc": (0.6627, 0.8194),
    "ftp75": (0.6548, 0.9120),
    "artemis-urban": (0.8571, 0.9305),
    "artemis-rural": (0.6548, 0.9249),
    "artemis-motorway130": (0.5238, 0.8769),
}
# ΔSOC_imp % vs BM5 of front only (BM3) and rear only (BM4) on the physical set-up, where they differ
# (thesis: BM3 ≈ BM4, which the thesis set-up reproduces: tests/validation/).
SINGLE_MOTOR = {
    "nedc": (-3.17, 4.13),
    "ftp75": (-5.61, 1.99),
    "artemis-urban": (-11.50, -4.96),
    "artemis-rural": (-3.14, 2.46),
    "artemis-motorway130": (-1.28, 5.19),
}
# The oracle's gain over 50:50 on the Artemis stand-ins, physical plant, ideal clutch, 60 °C, as last
# reached (the thesis's AVL cycles gave 4.58, 4.45, 5.29; ours are a snapshot, not a comparison).
HELD_OUT_IMPROVEMENT = {"artemis-urban": 4.41, "artemis-rural": 3.53, "artemis-motorway130": 3.57}


@pytest.fixture(scope="module")
def study(root):
    return read_study(root / "docs" / "study" / "results.csv")


@pytest.fixture(scope="module")
def results():
    return validate_cycles(jobs=2)


@pytest.mark.slow
@pytest.mark.parametrize("cycle,design", [("nedc", "BM3"), ("nedc", "BM4"), ("artemis-urban", "BM13")])
def test_the_shipped_study_is_this_codes(study, opener_process, cycle, design):
    p = opener_process("simulate", "--cycle", cycle, "--strategy", design, "--no-sync", "--hold-temperatures", "60",
                       "--no-reference", "--json", "--no-progress")
    assert p.returncode == 0, p.stderr
    row = next(r for r in study if r["cycle"] == cycle and r["design"] == design)
    sim = json.loads(p.stdout)
    assert sim["dsoc_pct"] == pytest.approx(float(row["dsoc_pct"]), rel=1e-9)
    assert sim["switches"] == int(row["switches"])


def test_the_shipped_studys_orderings_are_unchanged(study):
    tau = orderings(study)
    assert set(tau) == set(TAU)
    for cycle, (by_dsoc, by_switches) in TAU.items():
        assert tau[cycle]["designs"] == 19
        assert tau[cycle]["dsoc_imp_pct"] == pytest.approx(by_dsoc, abs=0.0001), cycle
        assert tau[cycle]["switches"] == pytest.approx(by_switches, abs=0.0001), cycle


def test_the_shipped_studys_single_motor_designs_are_unchanged(study):
    got = single_motor(study)
    for cycle, (bm3, bm4) in SINGLE_MOTOR.items():
        (ours3, _), (ours4, _) = got[cycle]["BM3"], got[cycle]["BM4"]
        assert (ours3, ours4) == pytest.approx((bm3, bm4), abs=0.005), cycle


@pytest.mark.slow
def test_the_oracles_gain_on_the_artemis_cycles_is_unchanged(results):
    by = {r.cycle: r for r in results}
    assert set(HELD_OUT_CYCLES) == set(HELD_OUT_IMPROVEMENT)
    for cycle, ours in HELD_OUT_IMPROVEMENT.items():
        assert by[cycle].improvement_pct == pytest.approx(ours, abs=0.005), cycle


@pytest.mark.slow
def test_improvement_between_3_and_9_percent_everywhere(results):
    assert {r.cycle for r in results} == set(BUILTIN)
    for r in results:
        assert 3.0 <= r.improvement_pct <= 9.0, r.cycle


@pytest.mark.slow
def test_energy_balance_and_tracking_on_every_cycle(results):
    for r in results:
        for pol, m in r.metrics.items():
            assert abs(m["energy_balance_residual_pct"]) < 0.5
            assert abs(m["energy_balance_soc_residual_pct"]) < 0.5
            assert m["speed_rms_error_kmh"] <= 1.0, (r.cycle, pol)


def test_top_speed_and_acceleration(params):
    assert 135.0 <= performance.top_speed_kmh(params) <= 145.0
    t = performance.acceleration_time_s(params)
    assert t is not None and 6.0 < t < 16.0
