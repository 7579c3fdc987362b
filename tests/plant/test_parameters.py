"""Parameter file validation: every malformed case is one line naming the file and the problem."""

import re
from pathlib import Path

import pytest

from vehicle_sim.plant.parameters import DEFAULT_PARAMS, ParameterError, load_params

TEXT = DEFAULT_PARAMS.read_text()


def write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "p.toml"
    f.write_text(text)
    return f


def test_shipped_file_loads_with_digest(params):
    assert params.meta.version == "1.1.0" and len(params.digest) == 16
    assert params.vehicle.mass_kg > 1000 and params.driveline.ratio == pytest.approx(8.52)


CASES = [
    (lambda t: t.replace("[clutch]", "[klutch]"), "unknown section [klutch]"),
    (lambda t: re.sub(r"^mass_kg = .*$", "", t, flags=re.M), "missing key vehicle.mass_kg"),
    (lambda t: t.replace("[vehicle]\n", "[vehicle]\nmass_lbs = 1\n"), "unknown key vehicle.mass_lbs"),
    (lambda t: re.sub(r"^mass_kg = .*$", 'mass_kg = "heavy"', t, flags=re.M), "vehicle.mass_kg: expected a number"),
    (lambda t: re.sub(r"^mass_kg = .*$", "mass_kg = -5", t, flags=re.M), "vehicle.mass_kg: must be > 0"),
    (lambda t: re.sub(r"^eta_tr = .*$", "eta_tr = 1.5", t, flags=re.M), "driveline.eta_tr: must lie in [0, 1]"),
    (lambda t: re.sub(r"^ocv_soc = .*$", "ocv_soc = [0.0, 0.2, 0.1, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0]", t, flags=re.M),
     "battery.ocv_soc: must be strictly increasing"),
    (lambda t: re.sub(r"^charge_limit_w = .*$", "charge_limit_w = [1.0, 2.0]", t, flags=re.M),
     "battery.charge_limit_w: has 2 values"),
    (lambda t: re.sub(r"^taper_start_rpm = .*$", "taper_start_rpm = 12000.0", t, flags=re.M),
     "pmsm.taper_start_rpm: must be below pmsm.max_speed_rpm"),
    (lambda t: re.sub(r"^both_motors_recuperate = .*$", "both_motors_recuperate = 1", t, flags=re.M),
     "esp_hev.both_motors_recuperate: expected true or false"),
    (lambda t: t.replace("[clutch]\n", "[clutch]\nsync_power_w = -1.0\n"), "clutch.sync_power_w: must be >= 0"),
    (lambda t: t + "\n[vehicle\n", "not valid TOML"),
    (lambda t: t.replace("[thermal]", "thermal = 3\n[thermal2]"), "unknown section"),
]


@pytest.mark.parametrize("edit, message", CASES)
def test_malformed_parameter_files(tmp_path, edit, message):
    f = write(tmp_path, edit(TEXT))
    with pytest.raises(ParameterError) as exc:
        load_params(f)
    msg = str(exc.value)
    assert message in msg and str(f) in msg and "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(ParameterError, match="cannot read parameter file"):
        load_params(tmp_path / "none.toml")


def test_replace_overrides_a_key(params):
    p = params.replace(vehicle__mass_kg=1500.0)
    assert p.vehicle.mass_kg == 1500.0 and params.vehicle.mass_kg != 1500.0


def test_a_key_added_after_1_0_0_may_be_left_out(tmp_path, params):
    # clutch.sync_power_w came with the synchronisation-sensitivity study; a file from before
    # loads as the plant it described (0 W), one that gives it gets its value.
    assert "sync_power_w" not in TEXT and params.clutch.sync_power_w == 0.0
    given = load_params(write(tmp_path, TEXT.replace("[clutch]\n", "[clutch]\nsync_power_w = 1500.0\n")))
    assert given.clutch.sync_power_w == 1500.0
