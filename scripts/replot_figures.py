#!/usr/bin/env python3
"""Redraw the figures the docs ship from what the studies saved, without running the studies again.

    python scripts/replot_figures.py [--only plant|study|study_chapter3_3|thermal|track]

* docs/study (``opener study``, chapter 3.2) and docs/study_chapter3_3 (``--preset chapter3.3``):
  fig. 3.7-3.10 and 3.19 from results.csv; fig. 3.6 and 3.18 need one or two offline runs of
  FTP-75 (under a minute each), run here with the study's set-up.
* docs/figures (fig. 2.5, 3.1, C.1; scripts/validate_plant.py and scripts/generate_calibration.py
  draw them too), docs/thermal/fig4_3_sensitivity.png and docs/track/courses.png: from the models.

What this cannot redraw is made by the run that wrote it: fig. 3.17 (its training history is
not saved: ``opener train-predictor``), fig. 4.6-4.8 and the scenarios' (scripts/thermal_study.py),
fig. 5.2-5.5 (the track logs are not committed: scripts/track_study.py).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbc.common.cli import OneLineParser  # noqa: E402
from vehicle_sim.bench.studies import chapter3, chapter3_3  # noqa: E402
from vehicle_sim.plant.model import PlantOptions  # noqa: E402

NUMBERS = ("dsoc_pct", "dsoc_imp_pct", "switches", "switches_per_s", "min_dt_s", "energy_kwh", "distance_km",
           "duration_s", "wall_s")


def _results(path: Path) -> dict:
    out = {}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            out[(r["cycle"], r["design"])] = {k: (float(r[k]) if r.get(k) not in (None, "") else None) for k in NUMBERS}
    return out


def study(folder: Path, sync: bool, cycles: list[str]) -> list[Path]:
    results = _results(folder / "results.csv")
    designs = sorted({d for _, d in results}, key=lambda d: (len(d), d))
    cfg = chapter3.StudyConfig(cycles=[c for c in cycles if any((c, d) in results for d in designs)],
                               strategies=designs, options=PlantOptions(sync=sync, hold_temperatures_c=60.0),
                               out=folder)
    s = chapter3.Study(cfg, results, {}, 0.0)
    files = chapter3._write_figures(s, folder)  # noqa: SLF001 - the study's own figure writer
    if chapter3_3.applies(s):
        files += [p for p in (chapter3_3.interval_figure(s, folder / "fig3_19_prediction_interval.png"),
                              chapter3_3.closeup_figure(s, folder / "fig3_18_sync_closeup.png")) if p]
    return files


def plant(folder: Path) -> list[Path]:
    sys.path.insert(0, str(ROOT / "scripts"))
    import generate_calibration

    from firmware_py.core.motor_map import DEFAULT_MAP, load_motor_map
    from vehicle_sim.bench.offline import plots
    from vehicle_sim.plant.parameters import load_params

    params = load_params()
    generate_calibration.plot(load_motor_map(DEFAULT_MAP), folder / "fig3_1_uf_table.png")
    return [plots.efficiency_map(params, folder / "fig2_5_efficiency_map.png"),
            plots.cycle_traces(folder / "figC_1_cycles.png"),
            plots.oracle_split_map(params, folder / "fig3_1_oracle_split.png"), folder / "fig3_1_uf_table.png"]


def thermal(folder: Path) -> list[Path]:
    sys.path.insert(0, str(ROOT / "scripts"))
    import thermal_study

    thermal_study.sensitivity(folder)
    return [folder / "fig4_3_sensitivity.png"]


def track(folder: Path) -> list[Path]:
    sys.path.insert(0, str(ROOT / "scripts"))
    import track_study

    return [track_study.plot_courses(folder)]


def main() -> int:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("plant", "study", "study_chapter3_3", "thermal", "track"))
    a = ap.parse_args()
    docs = ROOT / "docs"
    jobs = {"plant": lambda: plant(docs / "figures"),
            "study": lambda: study(docs / "study", False, ["nedc", *chapter3.REAL_LIFE]),
            "study_chapter3_3": lambda: study(docs / "study_chapter3_3", True, list(chapter3.REAL_LIFE)),
            "thermal": lambda: thermal(docs / "thermal"), "track": lambda: track(docs / "track")}
    for name, job in jobs.items():
        if a.only in (None, name):
            for p in job():
                print(p.relative_to(ROOT))
    return 0


if __name__ == "__main__":
    sys.exit(main())
