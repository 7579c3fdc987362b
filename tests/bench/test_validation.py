"""The plant against the thesis (appendix B) on every shipped cycle: the bounds of docs/plant.md, Validation."""

import pytest

from vehicle_sim.bench.offline import performance
from vehicle_sim.bench.offline.validation import THESIS_DSOC, check, validate_cycles
from vehicle_sim.driving.cycles import BUILTIN


@pytest.fixture(scope="module")
def results():
    return validate_cycles(jobs=2)


@pytest.mark.slow
def test_every_bound_holds(results):
    assert check(results) == []


@pytest.mark.slow
def test_dsoc_within_ten_percent_of_thesis(results):
    by = {r.cycle: r for r in results}
    for (cyc, pol), ref in THESIS_DSOC.items():
        assert by[cyc].metrics[pol]["dsoc_pct"] == pytest.approx(ref, rel=0.10)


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
