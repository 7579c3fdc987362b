"""ECU calibration loading: the shipped files, and every malformed case as a one-line error."""

import json

import numpy as np
import pytest

from firmware_py.core.calibration import DEFAULT_ECU, CalibrationError, load_calibration, load_ecu
from firmware_py.core.motor_map import DEFAULT_MAP, load_motor_map

ECU_TEXT = DEFAULT_ECU.read_text()


def test_shipped_calibration_loads():
    cal = load_calibration()
    assert cal.ecu.strategy == "BM13"
    names = set(cal.ecu.designs)
    assert {f"BM{i}" for i in range(1, 21)} <= names and "BM13T" in names
    d = cal.design("BM13")
    assert (d.kind, d.alpha_nm, d.beta_nm) == ("threshold", 40.0, 10.0)
    assert [cal.design(f"BM{i}").dt_s for i in range(6, 13)] == [30, 20, 10, 5, 2, 1, 0]
    ab = [(cal.design(f"BM{i}").alpha_nm, cal.design(f"BM{i}").beta_nm) for i in range(13, 21)]
    assert ab == [(40, 10), (30, 30), (20, 2), (10, 10), (10, 2), (5, 1), (2, 2), (0, 0)]
    mm = cal.motor_map
    assert mm.uf_grid == tuple(round(0.05 * i, 2) for i in range(11))
    assert mm.meta["plant"] == "peugeot-3008-e4wd-opener" and mm.meta["plant_params_sha256"]
    assert mm.traction.u_f.shape == (85, 41, 5, 4, 4)
    assert mm.envelope.peak_torque_nm == 210.0


def test_motor_map_matches_the_shipped_plant(params):
    """The generated tables must come from the plant parameter file in the tree."""
    mm = load_motor_map()
    assert mm.meta["plant_params_sha256"] == params.digest, "regenerate: python scripts/generate_calibration.py"
    assert mm.meta["plant_version"] == params.meta.version


ECU_CASES = [
    (lambda t: t.replace("[pedal]", "[pedals]"), "missing section [pedal]"),
    (lambda t: t.replace('active = "BM13"', 'active = "BM42"'), "strategy.active: 'BM42' is not among the designs"),
    (lambda t: t.replace('kind = "threshold"\nalpha_nm = 40.0', 'kind = "hysteresis"\nalpha_nm = 40.0', 1),
     "designs.BM13.kind: expected one of"),
    (lambda t: t.replace("dt_s = 30.0", "dt_s = -1.0"), "designs.BM6.dt_s: must be >= 0"),
    (lambda t: t.replace("alpha_nm = 40.0\nbeta_nm = 10.0\ndescription = \"threshold", "beta_nm = 10.0\ndescription = \"threshold", 1),
     "missing key designs.BM13.alpha_nm"),
    (lambda t: t.replace("pedal_pct = [0.0, 2.0, 100.0]", "pedal_pct = [0.0, 2.0, 50.0]"), "pedal.pedal_pct: must cover 0 to 100"),
    (lambda t: t.replace("torque_fraction = [0.0, 0.0, 1.0]", "torque_fraction = [0.0, 1.0]"), "pedal.torque_fraction: has 2 values"),
    (lambda t: t.replace("stator_zero_c = 165.0", "stator_zero_c = 100.0"), "derating.stator_zero_c: must be above"),
    (lambda t: t.replace("alpha_per_s = 3.85e-3", 'alpha_per_s = "fast"'), "observer.alpha_per_s: expected a finite number"),
    (lambda t: t.replace("power_margin = 0.95", "power_margin = 1.5"), "battery.power_margin: must be <= 1"),
    (lambda t: t + "\n[strategy\n", "not valid TOML"),
]


@pytest.mark.parametrize("edit, message", ECU_CASES)
def test_malformed_ecu_calibration(tmp_path, edit, message):
    f = tmp_path / "ecu.toml"
    f.write_text(edit(ECU_TEXT))
    with pytest.raises(CalibrationError) as exc:
        load_ecu(f)
    msg = str(exc.value)
    assert message in msg and str(f) in msg and "\n" not in msg


def _arrays():
    with np.load(DEFAULT_MAP, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _save(path, arrays):
    np.savez(path, **arrays)
    return path


def _meta_edit(arrays, **changes):
    meta = json.loads(str(arrays["meta"]))
    meta.update(changes)
    arrays["meta"] = np.array(json.dumps(meta))
    return arrays


MAP_CASES = [
    (lambda a: {k: v for k, v in a.items() if k != "traction_u_f"}, "missing array 'traction_u_f'"),
    (lambda a: {**a, "traction_u_f": a["traction_u_f"][:, :-1]}, "traction_u_f: shape"),
    (lambda a: {**a, "traction_speed_rpm": a["traction_speed_rpm"][::-1].copy()}, "traction_speed_rpm: axis must be strictly increasing"),
    (lambda a: {**a, "traction_u_f": a["traction_u_f"] + 0.01}, "values must lie on the u_f grid"),
    (lambda a: {**a, "traction_u_f": np.where(a["traction_u_f"] > 0, 1.5, 0.0)}, "values must lie in [0, 1]"),
    (lambda a: {**a, "recuperation_u_f": np.full_like(a["recuperation_u_f"], np.nan)}, "recuperation_u_f: contains non-finite values"),
    (lambda a: {**a, "threshold_torque_nm": a["threshold_torque_nm"][:-1]}, "threshold_torque_nm: shape"),
    (lambda a: {**a, "meta": np.array("{not json")}, "meta: not valid JSON"),
    (lambda a: _meta_edit(a, format="something-else/9"), "meta.format: expected"),
    (lambda a: _meta_edit({**a}, uf_grid=[0.5, 0.0]), "meta.uf_grid"),
    (lambda a: {**a, "recuperation_torque_nm": -a["recuperation_torque_nm"][::-1].copy()}, "recuperation torques must be <= 0"),
]


@pytest.mark.parametrize("edit, message", MAP_CASES)
def test_malformed_motor_map(tmp_path, edit, message):
    f = _save(tmp_path / "map.npz", edit(_arrays()))
    with pytest.raises(CalibrationError) as exc:
        load_motor_map(f)
    msg = str(exc.value)
    assert message in msg and str(f) in msg and "\n" not in msg


def test_missing_truncated_and_foreign_map_files(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read calibration file"):
        load_motor_map(tmp_path / "none.npz")
    data = DEFAULT_MAP.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CalibrationError, match="not a readable motor map"):
        load_motor_map(cut)
    txt = tmp_path / "text.npz"
    txt.write_text("hello")
    with pytest.raises(CalibrationError, match="not a readable motor map"):
        load_motor_map(txt)


def test_unknown_strategy_is_a_calibration_error():
    with pytest.raises(CalibrationError, match="unknown strategy 'BM99'"):
        load_calibration().design("BM99")
