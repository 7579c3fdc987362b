#!/usr/bin/env python3
"""Chapter 5 on the rig: both courses x BM5, BM2, BM13 x 3 runs, then the
distance-based analysis of each course's nine logs, into docs/track/.

    python scripts/track_study.py [--out docs/track] [--seed 1] [--runs 3] [BUS OPTIONS]
    python scripts/track_study.py --report-only      # analyse the logs already there again

--design paired (default): every strategy gets the same drivers (seeds
S..S+runs-1), a comparison the proving ground could not have; nothing leaves
the corridor (the nine runs are three drivers, three times). --design
independent: every run its own driver (strategy k gets seeds S+k*runs...), as
on the proving ground; the corridor has outliers to exclude. The runs are `opener track`
(two processes where a bus is there - vcan0, or -i/-c - else embedded);
the logs go to logs/track/study/ (not committed: 18 logs, ~60 MB).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from vehicle_sim.driving.courses import get_course, speed_plan

ROOT = Path(__file__).resolve().parents[1]
STRATEGIES = ("BM5", "BM2", "BM13")


def plot_courses(out: Path) -> Path:
    """The two courses from above, coloured by the nominal driver's plan, and their
    elevation (our fig. 5.1)."""
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys.path.insert(0, str(ROOT))
    from vehicle_sim.bench.offline import plotstyle as ps

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), gridspec_kw={"height_ratios": [3, 1.2]})
    for col, name in enumerate(("1", "2")):
        c = get_course(name)
        x, y = c.layout_xy()
        v = speed_plan(c) * 3.6
        ax = axes[0, col]
        sc = ax.scatter(x, y, c=v, s=2, cmap="viridis")
        ax.plot(x[0], y[0], "o", color=ps.REFERENCE)
        ax.set_aspect("equal")
        ax.set_title(c.name + "\n" + "\n".join(textwrap.wrap(c.description, 50)), fontsize=9)
        ax.set(xlabel=ps.label("x", "m"), ylabel=ps.label("y", "m"))
        fig.colorbar(sc, ax=ax, label=ps.label("planned speed", "km/h"), shrink=0.8)
        ax2 = axes[1, col]
        ax2.plot(c.s, c.elevation_m(), color=ps.series_colour(1))
        ax2.set(xlabel=ps.label("distance", "m"), ylabel=ps.label("elevation", "m"))
        ax2.yaxis.label.set_color(ps.series_colour(1))
        ax2.grid(alpha=0.3)
        ax2b = ax2.twinx()
        with np.errstate(divide="ignore"):
            ax2b.plot(c.s, np.minimum(1 / np.maximum(np.abs(c.curvature), 1e-9), 200), color="0.6", lw=0.7)
        ax2b.set_ylabel("curve radius [m] (capped at 200)", color="0.5")
    fig.tight_layout()
    return ps.save(fig, out / "courses.png")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--design", choices=("paired", "independent"), default="paired")
    ap.add_argument("--out", type=Path, help="default docs/track/DESIGN")
    ap.add_argument("--logs", type=Path, help="default logs/track/study/DESIGN")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--courses", nargs="+", default=["1", "2"])
    ap.add_argument("--report-only", action="store_true", help="analyse the logs in --logs again, drive nothing")
    ap.add_argument("--embedded", action="store_true", help="ECU, plant and recorder in one process (lossless logs)")
    ap.add_argument("-i", "--interface")
    ap.add_argument("-c", "--channel")
    a = ap.parse_args()
    a.out = a.out or ROOT / "docs" / "track" / a.design
    a.logs = a.logs or ROOT / "logs" / "track" / "study" / a.design
    bus = (["-i", a.interface] if a.interface else []) + (["-c", a.channel] if a.channel else [])
    bus += ["--embedded"] if a.embedded else []
    opener = [sys.executable, "-m", "vehicle_sim.commands"]
    t0 = time.monotonic()
    for course in a.courses:
        cdir = a.logs / f"course{course}"
        if not a.report_only:
            cdir.mkdir(parents=True, exist_ok=True)
            for old in cdir.glob("*.mcap"):
                old.unlink()
            for k, strat in enumerate(STRATEGIES):
                seed = a.seed + (k * a.runs if a.design == "independent" else 0)
                r = subprocess.run([*opener, "track", "--course", course, "--strategy", strat, "--runs", str(a.runs),
                                    "--seed", str(seed), "--log-dir", str(cdir), *bus], cwd=ROOT)
                if r.returncode:
                    return r.returncode
        logs = sorted(str(p) for p in cdir.glob("*.mcap"))
        r = subprocess.run([*opener, "analyze", *logs, "--out", str(a.out)], cwd=ROOT)
        if r.returncode:
            return r.returncode
    print(f"track study: {time.monotonic() - t0:.0f} s wall; {plot_courses(a.out.parent)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
