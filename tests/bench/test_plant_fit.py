"""The calibration fit (vehicle_sim/bench/offline/plant_fit.py, scripts/calibrate_plant.py):
the four thesis numbers it was fitted to are reproduced, as recorded in docs/plant.md.
This is "the fit reproduces", not validation: tests/validation/ holds the plant on the
thesis set-up to what the fit never saw, tests/bench/test_regression_plant.py the physical
plant to the figures it reached last time."""

import re
import subprocess
import sys

import pytest

from vehicle_sim.bench.offline import plant_fit
from vehicle_sim.bench.offline.validation import THESIS_DSOC
from vehicle_sim.plant.parameters import DEFAULT_PARAMS, load_params

LABEL = {"50:50 (BM5)": "fifty", "optimal (BM1, oracle)": "oracle"}
BEGIN, END = "<!-- calibrate_plant: begin -->", "<!-- calibrate_plant: end -->"


def recorded(root):
    """The calibration record of docs/plant.md: ΔSOC % per target as the script wrote it."""
    text = (root / "docs" / "plant.md").read_text(encoding="utf-8")
    block = text.split(BEGIN)[1].split(END)[0]
    out = {}
    for m in re.finditer(r"^\| (\S+) \| (50:50 \(BM5\)|optimal \(BM1, oracle\)) \| ([\d.]+) \| ([\d.]+) \| ([+-][\d.]+) % \|$",
                         block, re.M):
        out[(m.group(1), LABEL[m.group(2)])] = (float(m.group(4)), float(m.group(5)))
    return out


@pytest.mark.slow
def test_the_shipped_file_reproduces_the_fit_record(root):
    rec = recorded(root)
    assert set(rec) == set(THESIS_DSOC)
    got = plant_fit.dsoc(plant_fit.shipped_values(), jobs=2)
    res = dict(zip(plant_fit.TARGETS, plant_fit.residuals_pct(got)))
    for t, (dsoc, residual) in rec.items():
        assert got[t] == pytest.approx(dsoc, abs=0.0005), t
        assert res[t] == pytest.approx(residual, abs=0.005), t


def test_residuals_are_relative_percent():
    got = {t: v * 1.1 for t, v in THESIS_DSOC.items()}
    got[("nedc", "fifty")] = THESIS_DSOC[("nedc", "fifty")] * 0.95
    r = dict(zip(plant_fit.TARGETS, plant_fit.residuals_pct(got)))
    assert r[("nedc", "fifty")] == pytest.approx(-5.0)
    assert r[("ftp75", "oracle")] == pytest.approx(10.0)


def test_the_start_and_the_file_lie_inside_the_bounds():
    shipped = plant_fit.shipped_values()
    for f in plant_fit.FREE:
        assert f.lower < f.start < f.upper, f.name
        assert f.lower <= shipped[f.name] <= f.upper, f.name
        assert f.why


def test_write_params_changes_the_free_values_only_and_never_overwrites(tmp_path):
    values = {f.name: round((f.lower + f.upper) / 2, f.decimals) for f in plant_fit.FREE}
    out = tmp_path / "fitted.toml"
    plant_fit.write_params(values, out)
    new, old = load_params(out), load_params()
    for f in plant_fit.FREE:
        assert getattr(getattr(new, f.section), f.key) == values[f.name]
    for section in ("vehicle", "driveline", "pmsm", "battery", "clutch", "esp_hev", "thermal"):
        a, b = getattr(new, section), getattr(old, section)
        for k in vars(b):
            if f"{section}.{k}" not in values:
                assert getattr(a, k) == getattr(b, k), (section, k)
    # Every comment of the file is kept.
    comments = lambda text: [ln.split("#", 1)[1] for ln in text.splitlines() if "#" in ln]  # noqa: E731
    assert comments(out.read_text()) == comments(DEFAULT_PARAMS.read_text())
    with pytest.raises(FileExistsError):
        plant_fit.write_params(values, out)


@pytest.mark.parametrize("args,says", [
    (["--write", "x.toml"], "--write needs --fit"),
    (["--fit", "--write", "EXISTING"], "exists"),
    (["--params", "nowhere.toml"], "nowhere.toml"),
])
def test_the_script_refuses_in_one_line(root, tmp_path, args, says):
    existing = tmp_path / "have.toml"
    existing.write_text("x")
    args = [str(existing) if a == "EXISTING" else a for a in args]
    p = subprocess.run([sys.executable, str(root / "scripts" / "calibrate_plant.py"), *args], capture_output=True,
                       text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and says in p.stderr, p.stderr
    assert existing.read_text() == "x"
