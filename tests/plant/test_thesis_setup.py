"""The thesis set-up's switches, one step at a time (docs/thesis_setup.md): each does what its
citation says, and the physical set-up is what it was."""

from __future__ import annotations

import dataclasses

import pytest

from vehicle_sim.plant.model import (
    THESIS_SWITCHES,
    Plant,
    PlantInputs,
    PlantOptions,
    thesis_options,
    thesis_switches,
)
from vehicle_sim.plant.pmsm import PMSM


def _cruise(plant: Plant, torque_front: float, torque_rear: float, v: float = 20.0, steps: int = 50):
    """Hold a speed with the given axle torques: (state, sensors) of the last step."""
    s = dataclasses.replace(plant.initial_state(), v=v, w_front=v * plant.lon.ratio / plant.lon.r)
    u = PlantInputs(torque_cmd_front_nm=torque_front, torque_cmd_rear_nm=torque_rear, front_clutch_close=True)
    sens = None
    for _ in range(steps):
        s, sens = plant.step(s, u)
        s = dataclasses.replace(s, v=v)
    return s, sens


def test_the_physical_set_up_is_the_default():
    o = PlantOptions()
    assert (o.setup, o.sync, o.hold_temperatures_c, o.idle_losses, o.current_limit, o.auxiliaries) == \
        ("physical", True, None, True, True, True)


def test_the_thesis_switches_come_from_the_set_up_file():
    sw = thesis_switches()
    assert set(sw) == set(THESIS_SWITCHES)
    assert sw == {"sync": False, "hold_temperatures_c": 60.0, "idle_losses": False, "current_limit": False,
                  "auxiliaries": False}
    o = thesis_options()
    assert o.setup == "thesis" and not o.sync and o.hold_temperatures_c == 60.0
    assert thesis_options(sync=True).sync                     # §3.3.3's model for tables 3.6-3.8
    assert thesis_options(idle_losses=True).idle_losses       # one effect back on: a controlled experiment


def test_a_motor_given_no_torque_draws_nothing_on_the_thesis_set_up(params):
    # Eq. 3.4: the front at u_f = 0 costs nothing, and so does the rear at u_f = 1 (BM3).
    _, phys = _cruise(Plant(params, PlantOptions(sync=False, hold_temperatures_c=60.0)), 40.0, 0.0)
    _, thesis = _cruise(Plant(params, thesis_options()), 40.0, 0.0)
    assert phys.p_el_rear > 200.0           # energised at zero torque: iron, friction, inverter standby
    assert thesis.p_el_rear == 0.0
    # A motor with torque: the same map (V_DC sags a little less without the idle rear).
    assert thesis.p_el_front == pytest.approx(phys.p_el_front, rel=1e-3)


def test_the_temperatures_stay_at_60_c(params):
    s, _ = _cruise(Plant(params, thesis_options()), 150.0, 150.0, steps=200)
    assert (s.t_stat_f, s.t_rot_f, s.t_stat_r, s.t_rot_r, s.t_cool) == (60.0,) * 5


def test_no_current_limit_leaves_the_envelope_of_fig_2_5(params):
    limited, envelope = PMSM(params.pmsm), PMSM(params.pmsm, current_limit=False)
    p_rated = params.pmsm.rated_power_w
    for w in (50.0, 150.0, 230.0):   # the constant-torque range, where a hot magnet runs out of current first
        # A hot magnet needs more current per Nm: the physical inverter's I_max cuts its torque ...
        assert limited.max_torque(w, 305.0, 120.0) < envelope.max_torque(w, 305.0, 120.0)
        # ... fig. 2.5 does not: 210 Nm to the corner, then 50 kW, whatever the temperature.
        assert envelope.max_torque(w, 305.0, 120.0) == pytest.approx(min(params.pmsm.peak_torque_nm, p_rated / w))
        # At the thesis's 60 °C the limit does not bind (the file sets it so: 210 Nm up to a 64 °C magnet).
        assert limited.max_torque(w, 305.0, 60.0) == envelope.max_torque(w, 305.0, 60.0)


def test_no_auxiliaries(params):
    p = params.replace(battery__auxiliary_power_w=1500.0)
    assert Plant(p, PlantOptions()).battery.aux_w == 1500.0
    assert Plant(p, thesis_options()).battery.aux_w == 0.0
