"""Every figure's colours (vehicle_sim/bench/offline/plotstyle.py): one per strategy, told apart with
any common colour-vision deficiency, and used by every module that draws."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import matplotlib.colors as mc
import numpy as np
import pytest

from vehicle_sim.bench.offline import plotstyle as ps

ROOT = Path(__file__).resolve().parents[2]
# Machado, Oliveira & Fernandes 2009: full-severity protanopia, deuteranopia, tritanopia on linear RGB.
CVD = {"normal vision": np.eye(3),
       "protanopia": np.array([[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216],
                               [-0.003882, -0.048116, 1.051998]]),
       "deuteranopia": np.array([[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413],
                                 [-0.011820, 0.042940, 0.968881]]),
       "tritanopia": np.array([[1.255528, -0.076749, -0.178779], [-0.078411, 0.930809, 0.147602],
                               [0.004733, 0.691367, 0.303900]])}
MIN_DELTA_E = 15.0   # CIE76; tab:red against tab:green is 7 for a deuteranope


def _lab(colour: str, m: np.ndarray) -> np.ndarray:
    c = np.array(mc.to_rgb(colour))
    rgb = np.clip(m @ np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4), 0.0, 1.0)
    xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]) @ rgb
    xyz = xyz / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def closest(colours: list[str]) -> tuple[float, str]:
    """The smallest colour difference between any two of ``colours``, and for whom."""
    return min((min(float(np.linalg.norm(_lab(a, m) - _lab(b, m))) for a, b in itertools.combinations(colours, 2)), who)
               for who, m in CVD.items())


@pytest.mark.parametrize("together", [
    ("BM5", "BM2", "BM13"),                                   # fig. 5.2-5.5, the track study
    ("BM5", "BM2", "BM13", "BM1", "BM13T", "THERMAL"),
    ("BM2", "BM13", "PRED4"),                                 # fig. 3.19
])
def test_strategies_that_meet_in_a_figure_stay_apart_for_everyone(together):
    colours = [ps.strategy_colour(s) for s in together]
    assert len(set(colours)) == len(colours)
    d, who = closest(colours + [ps.REFERENCE])
    assert d >= MIN_DELTA_E, (together, who, d)


def test_the_cycles_stay_apart_and_the_check_catches_red_against_green():
    d, who = closest(list(ps.CYCLE_COLOURS.values()))
    assert d >= MIN_DELTA_E, (who, d)
    d, who = closest(["tab:red", "tab:green"])
    assert d < MIN_DELTA_E and who == "deuteranopia"


def test_a_strategy_keeps_its_colour():
    assert ps.strategy_colour("BM5") == ps.strategy_colour("fifty") == ps.OKABE_ITO[0]
    assert ps.strategy_colour("TH40/10") == ps.strategy_colour("TH40/10") in ps.PALETTE


def test_every_module_that_draws_uses_the_style():
    drawing = [p for d in ("vehicle_sim", "scripts") for p in (ROOT / d).rglob("*.py")
               if re.search(r"import matplotlib\.pyplot|savefig\(", p.read_text()) and p.name != "plotstyle.py"]
    assert len(drawing) >= 8, drawing
    for p in drawing:
        assert "plotstyle" in p.read_text(), f"{p.relative_to(ROOT)} draws without vehicle_sim/bench/offline/plotstyle.py"
