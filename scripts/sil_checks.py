#!/usr/bin/env python3
"""Software-in-the-loop checks of the firmware, with the real ECU code against the plant.

    python scripts/sil_checks.py [--physical] [--jobs N] [--out docs/sil_checks.md]

* BM1 (the ECU's table) against the plant oracle's energy on NEDC, FTP-75 and
  the three stand-ins (bound: within 0.2 %);
* BM13 against BM2 on FTP-75: switches cut by >= 50 %, ΔSOC_imp within 0.5 pp;
* all twenty designs (and BM13T) on FTP-75 in the shape of appendix B.

Default set-up is the thesis's chapter-3 one (60 °C, ideal clutch); --physical
runs with synchronisation on and the thermal plant. Exits non-zero if a bound fails.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dbc.common.cli import OneLineParser
from firmware_py.core.calibration import load_calibration
from vehicle_sim.bench.studies.designs import ORACLE, Job, add_improvements, appendix_b_table, run_jobs
from vehicle_sim.driving.cycles import THESIS_SET
from vehicle_sim.plant.model import PlantOptions

DESIGNS = [f"BM{i}" for i in range(1, 21)] + ["BM13T"]


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--physical", action="store_true")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="also write the report as Markdown")
    a = ap.parse_args()
    opts = PlantOptions() if a.physical else PlantOptions(sync=False, hold_temperatures_c=60.0)
    setup = "physical (sync on, thermal plant)" if a.physical else "thesis ch. 3 (60 °C held, ideal clutch)"
    cal = load_calibration()
    jobs = [Job(c, d, opts) for c in THESIS_SET for d in (ORACLE, "BM1", "BM2", "BM5", "BM13")]
    jobs += [Job("ftp75", d, opts) for d in DESIGNS if d not in ("BM1", "BM2", "BM5", "BM13")]
    t0 = time.perf_counter()
    res = run_jobs(jobs, a.jobs)
    add_improvements(res)
    out = [f"# SIL checks, set-up: {setup}", ""]
    bad = []
    out.append("## BM1 (ECU table) against the plant oracle")
    out.append("")
    out.append("| cycle | oracle kWh | BM1 kWh | BM1 vs oracle | #switches oracle / BM1 |")
    out.append("|---|---|---|---|---|")
    for c in THESIS_SET:
        o, b = res[(c, ORACLE)], res[(c, "BM1")]
        d = (b["energy_kwh"] / o["energy_kwh"] - 1) * 100
        out.append(f"| {c} | {o['energy_kwh']:.4f} | {b['energy_kwh']:.4f} | {d:+.3f} % | {o['switches']} / {b['switches']} |")
        if abs(d) > 0.2:
            bad.append(f"{c}: BM1 is {d:+.3f} % from the oracle (bound 0.2 %)")
    out.append("")
    out.append("## BM13 against BM2")
    out.append("")
    out.append("| cycle | #sw BM2 | #sw BM13 | drop | ΔSOC_imp BM2 | ΔSOC_imp BM13 | difference (pp) | thesis drop |")
    out.append("|---|---|---|---|---|---|---|---|")
    thesis_drop = {"nedc": -36, "ftp75": -50, "artemis-urban": -77, "artemis-rural": -79, "artemis-motorway130": -83}
    for c in THESIS_SET:
        b2, b13 = res[(c, "BM2")], res[(c, "BM13")]
        drop = (b13["switches"] / b2["switches"] - 1) * 100 if b2["switches"] else 0.0
        dpp = b13["dsoc_imp_pct"] - b2["dsoc_imp_pct"]
        out.append(f"| {c} | {b2['switches']} | {b13['switches']} | {drop:.0f} % | {b2['dsoc_imp_pct']:.2f} | "
                   f"{b13['dsoc_imp_pct']:.2f} | {dpp:+.2f} | {thesis_drop[c]} % |")
        if c == "ftp75":
            if drop > -50:
                bad.append(f"ftp75: BM13 cuts switches by only {-drop:.0f} % (bound 50 %)")
            if abs(dpp) > 0.5:
                bad.append(f"ftp75: BM13's ΔSOC_imp is {dpp:+.2f} pp from BM2's (bound 0.5 pp)")
    out.append("")
    out.append("## All designs on FTP-75 (appendix B shape)")
    out.append("")
    desc = {d: cal.design(d).description for d in DESIGNS}
    out.append(appendix_b_table(res, "ftp75", DESIGNS[:5]))
    out.append("")
    out.append(appendix_b_table(res, "ftp75", DESIGNS[5:12]))
    out.append("")
    out.append(appendix_b_table(res, "ftp75", DESIGNS[12:]))
    out.append("")
    out.append("Designs: " + "; ".join(f"{d}: {desc[d]}" for d in DESIGNS))
    out.append("")
    out.append(f"{len(jobs)} runs in {time.perf_counter() - t0:.0f} s")
    text = "\n".join(out)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    if bad:
        print("\nBOUNDS NOT MET:\n" + "\n".join(f"  - {b}" for b in bad))
        return 1
    print("\nall SIL bounds hold")
    return 0


if __name__ == "__main__":
    sys.exit(main())
