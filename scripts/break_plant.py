#!/usr/bin/env python3
"""Run the validation tests against a plant broken on purpose: do they see it?

    python scripts/break_plant.py efficiency [pytest arguments]   # every motor's efficiency x 0.97
    python scripts/break_plant.py sync [pytest arguments]         # a synchronisation costs twice its energy

The break is a monkeypatch of this process, inherited by the validation's worker processes
(forked), so no file of the plant changes. Default pytest arguments: tests/validation -m validation.
A validation suite that passes here cannot tell that plant from the real one.
"""

from __future__ import annotations

import sys

import pytest

from vehicle_sim.plant import model
from vehicle_sim.plant.pmsm import PMSM

EFFICIENCY_FACTOR = 0.97
SYNC_FACTOR = 2.0


def break_efficiency(factor: float = EFFICIENCY_FACTOR) -> None:
    """η' = factor x η everywhere: a motor draws P_el / factor, a generator returns factor x P_el."""
    orig = PMSM.losses

    def losses(self, torque, omega, t_stat, t_rot, v_dc):
        cu, fe, mech, inv = orig(self, torque, omega, t_stat, t_rot, v_dc)
        p_el = torque * (omega if omega >= 0.0 else -omega) + cu + fe + mech + inv
        extra = p_el / factor - p_el if p_el > 0.0 else p_el * factor - p_el
        return cu + extra, fe, mech, inv   # booked as copper heat: the energy account still closes

    PMSM.losses = losses


def break_sync(factor: float = SYNC_FACTOR) -> None:
    """Every synchronisation and engagement draws factor x the battery energy it drew."""
    orig = model.free_rotor

    def free_rotor(*args):
        w1, p_el, loss, heat, e_spin, e_sync = orig(*args)
        if p_el != 0.0:
            extra = (factor - 1.0) * p_el
            dt = args[10]   # free_rotor(clutch, new_clutch, w_rotor, w_axle1, t_stat, t_rot, v_dc, motor, j, p, dt, ...)
            return w1, p_el + extra, loss + extra, (heat[0], heat[1], heat[2], heat[3] + extra), e_spin, e_sync + extra * dt
        return w1, p_el, loss, heat, e_spin, e_sync

    model.free_rotor = free_rotor


BREAKS = {"efficiency": break_efficiency, "sync": break_sync}


def main() -> int:
    if len(sys.argv) >= 2 and sys.argv[1] in ("-h", "--help"):
        print(f"usage: break_plant.py {{{','.join(BREAKS)}}} [pytest arguments]\n\n{(__doc__ or '').strip()}")
        return 0
    if len(sys.argv) < 2 or sys.argv[1] not in BREAKS:
        print(f"usage: break_plant.py {{{','.join(BREAKS)}}} [pytest arguments]", file=sys.stderr)
        return 2
    BREAKS[sys.argv[1]]()
    return int(pytest.main(sys.argv[2:] or ["tests/validation", "-m", "validation", "-p", "no:cacheprovider"]))


if __name__ == "__main__":
    sys.exit(main())
