"""The driver: tracking, pedals in range, seeded variation."""

import numpy as np
import pytest

from vehicle_sim.bench.offline.simulate import policy_factory
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.driving.driver import DriverVariation, ou_filter
from vehicle_sim.loop.runner import run_offline
from vehicle_sim.plant.model import PlantOptions


def _run(params, variation=None, cycle="udds", duration=300):
    return run_offline(get_cycle(cycle).truncated(duration), policy_factory("fifty"), params,
                       PlantOptions(), variation=variation)


def test_pedals_stay_in_range_and_never_both(params):
    s = _run(params).series
    assert s["accel_pct"].min() >= 0 and s["accel_pct"].max() <= 100
    assert s["brake_pct"].min() >= 0 and s["brake_pct"].max() <= 100
    assert not np.any((s["accel_pct"] > 0) & (s["brake_pct"] > 0))
    rest = s["v_ref"] + s["v"] == 0
    assert np.mean(s["brake_pct"][rest] > 0) > 0.9  # holds the brake at rest (releases just before a launch)


def test_seeded_variation_is_reproducible_and_differs_between_seeds(params):
    var = dict(start_delay_s=2.0, speed_offset_sigma=0.03, speed_offset_tau_s=20.0, brake_gain_sigma=0.2)
    a = _run(params, DriverVariation(seed=1, **var))
    b = _run(params, DriverVariation(seed=1, **var))
    c = _run(params, DriverVariation(seed=2, **var))
    np.testing.assert_array_equal(a.series["v"], b.series["v"])
    assert not np.array_equal(a.series["v"], c.series["v"])
    # the varied driver tracks its own (varied) target as well as the nominal one tracks the cycle
    assert a.metrics["speed_rms_error_kmh"] < 1.0
    nominal = _run(params)
    assert a.metrics["distance_km"] != pytest.approx(nominal.metrics["distance_km"], rel=1e-4)


def test_both_motors_recuperate_option(params):
    opts = PlantOptions(sync=False, hold_temperatures_c=60.0, both_motors_recuperate=True)
    r = run_offline(get_cycle("nedc").truncated(200), policy_factory("oracle"), params, opts)
    braking = r.series["brake_pct"] > 0
    assert np.any(r.series["m_f"][braking] < -1.0)  # the front recuperates too
    rear_only = run_offline(get_cycle("nedc").truncated(200), policy_factory("oracle"), params,
                            PlantOptions(sync=False, hold_temperatures_c=60.0))
    assert np.all(rear_only.series["m_f"][rear_only.series["brake_pct"] > 0] >= -1e-9)


@pytest.mark.parametrize("n", [0, 1, 7, 50_000])
def test_the_pedal_jitter_filter_is_scipys_lfilter_to_the_bit(n):
    """ou_filter stands in for scipy.signal.lfilter([1], [1, -a], w) to spare every run
    scipy.signal's import: the same numbers, bit for bit."""
    from scipy.signal import lfilter

    w = np.random.default_rng(n).standard_normal(n) * 0.1
    a = float(np.exp(-0.01 / 0.5))
    y = ou_filter(w, a)
    assert len(y) == n and all(type(x) is float for x in y)
    assert np.array_equal(np.array(y, dtype=float), lfilter([1.0], [1.0, -a], w)) if n else y == []
