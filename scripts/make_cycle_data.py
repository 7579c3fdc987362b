#!/usr/bin/env python3
"""Regenerate the shipped 1 Hz cycle files in vehicle_sim/data/cycles/.

Provenance, not a build step: the CSVs are committed. Run it with checkouts of
the two source repositories to reproduce them byte for byte:

    python scripts/make_cycle_data.py --fastsim PATH/TO/fastsim --carculator PATH/TO/carculator_utils

* UDDS, HWFET, US06, WLTC class 3b: NREL FASTSim, python/fastsim/resources/cycles/
  (Apache-2.0; the traces themselves are EPA / UNECE regulation data).
* Artemis (CADC) Urban, Rural Road, Motorway 130: carculator_utils,
  carculator_utils/data/driving_cycles/car.csv (BSD-3-Clause, Paul Scherrer
  Institut); cycles by M. André, INRETS (2004).

The Artemis cycles stand in for the thesis's proprietary AVL Urban, Extraurban
and Highway cycles, which "also include altitude profiles". They get a synthetic
altitude profile along distance: a sum of sines with fixed wavelengths and
phases, windowed so the route starts and ends at the same height (no net
climb, so ΔSOC is not biased by a one-way hill), scaled to a chosen peak grade.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from dbc.common.cli import OneLineParser

OUT = Path(__file__).resolve().parents[1] / "vehicle_sim" / "data" / "cycles"

FASTSIM = {
    "udds": ("udds.csv", "EPA Urban Dynamometer Driving Schedule (UDDS, FTP-72), 1369 s"),
    "hwfet": ("hwfet.csv", "EPA Highway Fuel Economy Test (HWFET), 765 s"),
    "us06": ("us06.csv", "EPA US06 Supplemental FTP (aggressive driving), 600 s"),
    "wltc3b": ("wltc_3b.csv", "WLTC class 3b (UNECE GTR 15), low+medium+high+extra-high, 1800 s"),
}
FASTSIM_SOURCE = ("NREL FASTSim python/fastsim/resources/cycles/{file} "
                  "(https://github.com/NREL/fastsim, Apache-2.0); original data EPA / UNECE GTR 15 (public)")

# name: (column, description, stand-in for, wavelengths m, phases rad, peak grade %)
ARTEMIS = {
    "artemis_urban": ("CADC Urban", "Artemis (CADC) Urban, 993 s", "AVL Urban",
                      (450.0, 1200.0, 2600.0), (0.3, 1.9, 4.1), 3.0),
    "artemis_rural": ("CADC Road", "Artemis (CADC) Rural Road, 1082 s", "AVL Extraurban",
                      (700.0, 1900.0, 4300.0), (2.2, 0.7, 5.3), 5.0),
    "artemis_motorway130": ("CADC Motorway 130", "Artemis (CADC) Motorway 130 km/h, 1068 s", "AVL Highway",
                            (1500.0, 4200.0, 9000.0), (1.1, 3.6, 0.4), 3.0),
}
CARCULATOR_SOURCE = ("carculator_utils carculator_utils/data/driving_cycles/car.csv column '{col}' "
                     "(https://github.com/Laboratory-for-Energy-Systems-Analysis/carculator_utils, "
                     "BSD-3-Clause, Paul Scherrer Institut); cycle: M. Andre, INRETS, 2004")


def write(name: str, t, v_kmh, grade, lines: list[str]) -> None:
    path = OUT / f"{name}.csv"
    with path.open("w", newline="") as fh:
        for line in lines:
            fh.write(f"# {line}\n")
        w = csv.writer(fh, lineterminator="\n")
        if grade is None:
            w.writerow(["time_s", "speed_kmh"])
            for a, b in zip(t, v_kmh):
                w.writerow([f"{a:g}", f"{b:.2f}"])
        else:
            w.writerow(["time_s", "speed_kmh", "grade_pct"])
            for a, b, c in zip(t, v_kmh, grade):
                w.writerow([f"{a:g}", f"{b:.2f}", f"{c:.3f}"])
    print(f"wrote {path}")


def altitude_grade(t, v_kmh, wavelengths, phases, peak_grade_pct):
    """Grade (%) per sample for a smooth closed altitude profile along distance."""
    s = np.concatenate([[0.0], np.cumsum((v_kmh[1:] + v_kmh[:-1]) / 2 / 3.6 * np.diff(t))])
    length = s[-1]
    x = np.linspace(0.0, length, 4001)
    h = sum(np.sin(2 * np.pi * x / lam + ph) for lam, ph in zip(wavelengths, phases))
    h = h - np.linspace(h[0], h[-1], x.size)        # same height at both ends
    h *= np.sin(np.pi * x / length) ** 0.25          # flat approach at start and finish
    grade = np.gradient(h, x)
    scale = peak_grade_pct / 100.0 / np.max(np.abs(grade))
    h *= scale
    g = np.gradient(h, x) * 100.0
    return np.interp(s, x, g), float(h.max() - h.min())


def main() -> None:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fastsim", type=Path, required=True, help="checkout of NREL/fastsim")
    ap.add_argument("--carculator", type=Path, required=True, help="checkout of carculator_utils")
    a = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for name, (fname, desc) in FASTSIM.items():
        rows = list(csv.reader((a.fastsim / "python/fastsim/resources/cycles" / fname).read_text(encoding="utf-8-sig").splitlines()))
        t = np.array([float(r[0]) for r in rows[1:]])
        v = np.array([float(r[1]) for r in rows[1:]]) * 3.6
        write(name, t, v, None, [f"cycle: {desc}", "source: " + FASTSIM_SOURCE.format(file=fname),
                                 "converted from m/s to km/h (2 decimals); grade 0"])
    rows = list(csv.reader((a.carculator / "carculator_utils/data/driving_cycles/car.csv").read_text().splitlines(), delimiter=";"))
    head = rows[0]
    for name, (col, desc, stand_in, lams, phs, peak) in ARTEMIS.items():
        j = head.index(col)
        vals = [float(r[j]) for r in rows[1:] if j < len(r) and r[j] != ""]
        last = max(i for i, x in enumerate(vals) if x > 0)
        vals = vals[: last + 2]  # trailing idle trimmed to 1 s after the final stop
        v = np.array(vals)
        t = np.arange(v.size, dtype=float)
        g, dh = altitude_grade(t, v, lams, phs, peak)
        write(name, t, v, g, [
            f"cycle: {desc}; public stand-in for the thesis's {stand_in} cycle",
            "source: " + CARCULATOR_SOURCE.format(col=col),
            f"grade_pct: synthetic closed altitude profile (scripts/make_cycle_data.py): "
            f"wavelengths {', '.join(f'{x:g}' for x in lams)} m, peak grade {peak:g} %, height span {dh:.1f} m",
        ])


if __name__ == "__main__":
    main()
