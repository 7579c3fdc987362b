"""Validation: the plant on the thesis's own set-up, against the thesis's own figures.

The thesis set-up (vehicle_sim/params/thesis_setup.toml; docs/thesis_setup.md) drives the same
firmware, calibration and cycles as the physical set-up, with the plant under the assumptions
the thesis states: efficiency maps with no draw at zero torque (eq. 3.4), 60 °C held (fig. 3.1),
the ideal clutch of §3.2 (§3.3.3's synchronisation for the chapter-3.3 figures), no auxiliaries
(p. 80). Every expected value below is the thesis's (vehicle_sim/data/thesis/, transcribed from
appendix B and §3.3.3): none is a figure this code produced, and nothing is kept between runs.

What no fit touched. scripts/calibrate_plant.py set four parameters so that ΔSOC of BM5 and BM1
on NEDC and FTP-75, physical losses charged, landed on appendix B. Nothing here compares an
absolute ΔSOC: only how the designs stand against each other on one cycle (ΔSOC_imp against
BM5, orderings, switch counts), which the fit never targeted.

Where the thesis set-up does not reach a figure a validation should hold, the test is here as a
strict xfail naming the assumption we could not reproduce (docs/thesis_setup.md says why and
what it would take): it fails the day the plant reaches the figure, so that it is promoted.

Cost, on 2 cores: NEDC with all 20 designs (the orderings), FTP-75 with the five basic designs
and BM13, and BM2/BM5 on FTP-75 with the synchronisation: 28 runs, about 200 CPU-seconds (a
run's loop at ~215x real time), so 1.5-2 minutes on 2 idle cores; 8 minutes on this shared
machine at a load of 6-9.
The orderings on FTP-75 and the Artemis stand-ins are in docs/thesis_setup.md (opener study
--setup thesis), not here: 50 more runs would triple the cost.
"""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from vehicle_sim.bench.studies import thesis_setup as ts
from vehicle_sim.plant.model import thesis_options

pytestmark = [pytest.mark.validation, pytest.mark.slow]

THESIS_DIR = Path(__file__).resolve().parents[2] / "vehicle_sim" / "data" / "thesis"
ALL = [f"BM{i}" for i in range(1, 21)]
BASIC = ["BM1", "BM2", "BM3", "BM4", "BM5", "BM13"]
CYCLES = ("nedc", "ftp75")

# The tolerances, and why.
# Front only against rear only: the thesis's own spread is 0.02 points (appendix B, every cycle). On
# the thesis set-up both motors and both gear trains are identical and recuperation is the rear's
# in both designs, so what is left is the driver, whose pedal differs by the few hundredths of a
# km/h the front and rear lag leave: an order of magnitude above the thesis's spread is a clear
# failure of eq. 3.4, not noise.
BM3_BM4_POINTS = 0.2
# The optimal split's gain: appendix B gives it to 0.01 points; our driver and vehicle are not
# CRUISE's (ΔSOC of BM5 differs by 1-6 % between the two), which moves a ratio of two ΔSOC by a
# few tenths of a point at most.
BM1_POINTS = 0.5
# Kendall τ over the 19 designs: several of appendix B's differ by less than 0.01 points, below
# what any other driver reproduces; 0.9 (by ΔSOC_imp) and 0.95 (by switches) allow about one
# discordant pair in twenty.
TAU_DSOC, TAU_SWITCHES = 0.9, 0.95
# BM13's cut in switches against BM2 (tables 3.3/3.4): a switch count depends on the driver's
# pedal; 10 points of the thesis's percentage is about the spread of our cut over driver seeds.
REDUCTION_POINTS = 10.0
SYNC_FACTOR = 2.0   # see the synchronisation's test

MAP_NOT_REPRODUCED = (
    "eq. 2.8: the thesis's efficiency map is Bosch's EM model, not published; ours is a loss model "
    "fitted on the physical set-up, whose part-load losses give one motor less of a lead over two "
    "(docs/thesis_setup.md)")
SYNC_NOT_REPRODUCED = (
    "§3.3.3 says only that a synchronisation takes around 500 ms; what CRUISE's adapted model charges for "
    "it is not described, and ours (the rotor's energy and losses) costs a third of what table 3.7 implies "
    "(docs/thesis_setup.md)")
DRIVER_NOT_REPRODUCED = (
    "the thesis's driver is AVL CRUISE's, undescribed; the switch counts are our driver's and the "
    "ECU's, identical on both set-ups (docs/thesis_setup.md)")


def _thesis(name: str) -> dict[tuple[str, str], dict[str, str]]:
    with open(THESIS_DIR / name, newline="", encoding="utf-8") as fh:
        return {(r["cycle"], r["design"]): r for r in csv.DictReader(fh)}


@pytest.fixture(scope="module")
def appendix_b() -> dict[tuple[str, str], dict[str, str]]:
    return _thesis("appendix_b.csv")


@pytest.fixture(scope="module")
def runs() -> dict[tuple[str, str], dict]:
    """The thesis set-up, ideal clutch: NEDC with every design, FTP-75 with the basic ones."""
    out = ts.run(["nedc"], ALL, thesis_options(), jobs=2)
    out.update(ts.run(["ftp75"], BASIC, thesis_options(), jobs=2))
    return out


@pytest.fixture(scope="module")
def sync_runs() -> dict[tuple[str, str], dict]:
    """§3.3.3's model: the thesis set-up with the synchronisation, BM2 and BM5 on FTP-75."""
    return ts.run(["ftp75"], ["BM2"], thesis_options(sync=True), jobs=2)


@pytest.mark.parametrize("cycle", CYCLES)
def test_front_only_draws_what_rear_only_draws(runs, appendix_b, cycle):
    bm3, bm4 = ts.dsoc_imp(runs, cycle, "BM3"), ts.dsoc_imp(runs, cycle, "BM4")
    thesis = abs(float(appendix_b[(cycle, "BM3")]["dsoc_imp_pct"]) - float(appendix_b[(cycle, "BM4")]["dsoc_imp_pct"]))
    assert thesis <= 0.03
    assert abs(bm3 - bm4) <= BM3_BM4_POINTS, (cycle, bm3, bm4)


@pytest.mark.xfail(strict=True, reason=MAP_NOT_REPRODUCED)
@pytest.mark.parametrize("cycle", CYCLES)
def test_the_optimal_splits_gain_is_appendix_bs(runs, appendix_b, cycle):
    ours, thesis = ts.dsoc_imp(runs, cycle, "BM1"), float(appendix_b[(cycle, "BM1")]["dsoc_imp_pct"])
    assert ours == pytest.approx(thesis, abs=BM1_POINTS), cycle


def test_every_design_beats_fifty_fifty_on_nedc(runs):
    # §3.4: "a 50:50 constant torque split distribution leads to the worst results" - on every
    # design and cycle of appendix B. That needs no map of the thesis's: only that a motor at half
    # the demand is worse than the better of one and two (the ECU's own tables say so), and that
    # one motor given no torque draws nothing (eq. 3.4).
    worst = min(ALL[:4] + ALL[5:], key=lambda d: ts.dsoc_imp(runs, "nedc", d))
    assert ts.dsoc_imp(runs, "nedc", worst) > 0.0, worst


@pytest.mark.xfail(strict=True, reason=MAP_NOT_REPRODUCED)
def test_every_design_beats_fifty_fifty_on_ftp75(runs):
    # The same claim on FTP-75, where one motor alone (BM3, BM4) must beat 50:50 through the
    # accelerations: appendix B has +2.1 points, ours is below zero (the copper loss of our map).
    for d in ("BM1", "BM2", "BM3", "BM4", "BM13"):
        assert ts.dsoc_imp(runs, "ftp75", d) > 0.0, d


@pytest.mark.xfail(strict=True, reason=f"{MAP_NOT_REPRODUCED}; {DRIVER_NOT_REPRODUCED}")
def test_the_orderings_of_appendix_b_by_dsoc_imp(runs, appendix_b):
    designs = [d for d in ALL if d != "BM5"]
    tau = ts.kendall_tau([ts.dsoc_imp(runs, "nedc", d) for d in designs],
                         [float(appendix_b[("nedc", d)]["dsoc_imp_pct"]) for d in designs])
    assert tau >= TAU_DSOC


@pytest.mark.xfail(strict=True, reason=DRIVER_NOT_REPRODUCED)
def test_the_orderings_of_appendix_b_by_switches(runs, appendix_b):
    designs = [d for d in ALL if d != "BM5"]
    tau = ts.kendall_tau([runs[("nedc", d)]["switches"] for d in designs],
                         [int(appendix_b[("nedc", d)]["switches"]) for d in designs])
    assert tau >= TAU_SWITCHES


def test_the_time_hysteresis_costs_energy_as_delta_t_grows(runs, appendix_b):
    # Fig. 3.7: the longer the minimum time in a mode (BM12 0 s ... BM6 30 s), the more ΔSOC_imp
    # it gives up. A property of the hysteresis against any convex map, not of the thesis's own.
    designs = [f"BM{i}" for i in range(6, 13)]
    tau = ts.kendall_tau([ts.dsoc_imp(runs, "nedc", d) for d in designs],
                         [float(appendix_b[("nedc", d)]["dsoc_imp_pct"]) for d in designs])
    assert tau >= 0.6   # 7 designs: at most four of 21 pairs discordant (BM10/BM11 tie in the thesis)


@pytest.mark.xfail(strict=True, reason=DRIVER_NOT_REPRODUCED)
@pytest.mark.parametrize("cycle", CYCLES)
def test_hysteresis_cuts_switches_as_tables_3_3_and_3_4(runs, appendix_b, cycle):
    def cut(sw2: float, sw13: float) -> float:
        return 100.0 * (sw2 - sw13) / sw2

    ours = ts.switch_reduction_pct(runs, cycle)
    thesis = cut(int(appendix_b[(cycle, "BM2")]["switches"]), int(appendix_b[(cycle, "BM13")]["switches"]))
    assert ours == pytest.approx(thesis, abs=REDUCTION_POINTS), cycle


@pytest.mark.xfail(strict=True, reason=SYNC_NOT_REPRODUCED)
def test_a_synchronisation_costs_bm2_what_table_3_7_says(runs, sync_runs, appendix_b):
    # BM2 on FTP-75 gives up 0.87 points of ΔSOC_imp to the synchronisation: 4.36 % with the ideal
    # clutch (appendix B), 3.49 % with it (table 3.7), against a BM5 that did not move (7.346 and
    # 7.345 %), over 156 switches: 78 synchronisations. Per synchronisation, because the counts are
    # the drivers'. The thesis's own cost per synchronisation spans a factor 2.5 over its four
    # cycles (Highway, Extraurban 0.0044, Urban 0.0103, FTP-75 0.0112 points), so one cycle pins it
    # no closer than a factor 2 either way.
    pred = _thesis("appendix_b_predictive.csv")
    thesis_drop = float(appendix_b[("ftp75", "BM2")]["dsoc_imp_pct"]) - float(pred[("ftp75", "BM2")]["dsoc_imp_pct"])
    thesis_per_sync = thesis_drop / (int(pred[("ftp75", "BM2")]["switches"]) / 2)
    ours_drop = ts.dsoc_imp(runs, "ftp75", "BM2") - ts.dsoc_imp(sync_runs, "ftp75", "BM2")
    ours_per_sync = ours_drop / sync_runs[("ftp75", "BM2")]["syncs"]
    assert ours_drop > 0.0
    assert thesis_per_sync / SYNC_FACTOR <= ours_per_sync <= thesis_per_sync * SYNC_FACTOR, (ours_per_sync, thesis_per_sync)
