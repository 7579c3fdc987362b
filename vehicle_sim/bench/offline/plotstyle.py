"""One look for every figure the rig draws: colours, units, legends.

* Colours: the Okabe-Ito palette (Okabe & Ito 2008, "Color Universal Design"), told apart by
  people with any of the common colour-vision deficiencies, then Paul Tol's "muted" colours for
  more series. A strategy keeps its colour in every figure (``strategy_colour``): the reference
  BM5 blue, BM2 orange, BM13 green, ... so fig. 5.2 and fig. 3.19 can be read side by side.
* Units: ``quantity [unit]`` everywhere (``label``), as cantools prints a DBC signal's unit.
* Legends: outside the axes (``legend_outside``), never over the data; ``save`` keeps them in the
  picture (bbox_inches="tight").

matplotlib is imported by the caller (deferred where a module draws only sometimes); this module
needs none of it until ``apply``/``legend_outside``/``save`` are handed its objects.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

# Okabe-Ito without yellow (#F0E442 vanishes on white) and black (kept for means, references, text).
OKABE_ITO = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9")
# Paul Tol's muted scheme, for the seventh series on.
TOL_MUTED = ("#332288", "#117733", "#882255", "#999933", "#44AA99", "#AA4499", "#DDCC77", "#CC6677", "#88CCEE")
PALETTE = OKABE_ITO + TOL_MUTED
REFERENCE = "#000000"   # means, thresholds, the thing the others are measured against
BAND = "0.85"           # a corridor or range behind the data

# The strategies that meet in one figure get colours far apart; the reference design is blue.
STRATEGY_COLOURS = {
    "BM5": OKABE_ITO[0], "fifty": OKABE_ITO[0],       # 50:50, the original vehicle: every figure's reference
    "BM2": OKABE_ITO[1],                              # suboptimal threshold line
    "BM13": OKABE_ITO[2],                             # threshold hysteresis (the thesis's recommendation)
    "BM1": OKABE_ITO[3], "oracle": OKABE_ITO[3],      # optimal table / the plant oracle
    "BM13T": OKABE_ITO[4],
    "THERMAL": OKABE_ITO[5],
    "PRED2": TOL_MUTED[0], "PRED4": TOL_MUTED[2], "PRED6": TOL_MUTED[4],
    "PERFECT2": TOL_MUTED[0], "PERFECT4": TOL_MUTED[2], "PERFECT6": TOL_MUTED[4],
    "BM3": TOL_MUTED[3], "BM4": TOL_MUTED[5],
}
CYCLE_COLOURS = {
    "nedc": OKABE_ITO[0], "ftp75": OKABE_ITO[1], "artemis-urban": OKABE_ITO[2],
    "artemis-rural": OKABE_ITO[3], "artemis-motorway130": OKABE_ITO[4],
}


def strategy_colour(name: str) -> str:
    """The colour of a strategy (a design BMx, PREDn, THERMAL, a bench policy, or any run label),
    the same in every figure; a name not in the table gets one of the palette's, always the same."""
    if name in STRATEGY_COLOURS:
        return STRATEGY_COLOURS[name]
    return PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]


def cycle_colour(name: str) -> str:
    """The colour of a driving cycle's series (fig. 3.7-3.10: one line per cycle)."""
    return CYCLE_COLOURS.get(name) or PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]


def series_colour(i: int) -> str:
    """The i-th colour for series that are neither strategies nor cycles (front / rear, ...)."""
    return PALETTE[i % len(PALETTE)]


def overlap_style(i: int) -> dict:
    """Line style and width of the i-th of several series that may lie on top of each other (the
    same drivers for every strategy): wide solid under narrower dashes and dots, so none hides another."""
    return {"ls": ("-", "--", ":", "-.")[i % 4], "lw": max(0.8, 2.2 - 0.6 * i)}


def label(quantity: str, unit: str | None = None) -> str:
    """An axis label: ``speed [km/h]``; no unit: the quantity alone (u_f, a count)."""
    return f"{quantity} [{unit}]" if unit else quantity


def apply(matplotlib) -> None:
    """The palette as matplotlib's default colour cycle: a series drawn without a colour gets one of ours."""
    from cycler import cycler  # matplotlib's own dependency

    matplotlib.rcParams["axes.prop_cycle"] = cycler(color=list(PALETTE))


def legend_outside(ax, handles=None, labels=None, where: str = "right", offset: float = 0.0, **kw):
    """The legend beside the axes (``right``) or under them (``below``), off the data. ``offset``
    (a share of the axes' width) moves it further right, past a twin axis's labels."""
    args: tuple[Any, ...]
    if handles is not None:
        args = (handles, labels)
    else:
        args = ()
    kw.setdefault("fontsize", 8)
    if where == "below":
        kw.setdefault("ncol", 6)
        return ax.legend(*args, loc="upper center", bbox_to_anchor=(0.5, -0.18), frameon=False, **kw)
    return ax.legend(*args, loc="upper left", bbox_to_anchor=(1.01 + offset, 1.0), borderaxespad=0.0, frameon=False,
                     **kw)


def save(fig, path: Path, dpi: int = 110) -> Path:
    """Write a figure with whatever sits outside its axes (a legend) inside the picture."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def matplotlib_dirs_usable(say) -> None:
    """Before matplotlib is imported: where its config or cache folder cannot be written (a read-only
    home, a container without one), point MPLCONFIGDIR at a temporary folder of this process and say so
    in one line, instead of matplotlib's own two-line warning. The figures are the same; its font
    cache is built again (about a second)."""
    import atexit
    import os
    import shutil
    import tempfile

    if os.environ.get("MPLCONFIGDIR"):
        wanted = [Path(os.environ["MPLCONFIGDIR"])]
    else:
        home = Path.home() if os.environ.get("HOME", "") != "" else Path("/nonexistent")
        wanted = [Path(os.environ.get("XDG_CONFIG_HOME") or home / ".config") / "matplotlib",
                  Path(os.environ.get("XDG_CACHE_HOME") or home / ".cache") / "matplotlib"]
    bad = None
    for d in wanted:
        try:
            d.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryFile(dir=d):
                pass
        except OSError:
            bad = d
            break
    if bad is None:
        return
    tmp = tempfile.mkdtemp(prefix="opener-matplotlib-")
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)
    os.environ["MPLCONFIGDIR"] = tmp
    say(f"matplotlib's folder {str(bad)!r} cannot be written: using a temporary one for this run")
