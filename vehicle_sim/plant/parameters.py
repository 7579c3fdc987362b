"""Plant parameter file: loading and validation.

The parameter file is TOML with one table per subsystem. Every key is
required; unknown keys are rejected too, because a misspelt key that silently
falls back to a default is how a plant drifts away from its review.

The file is read through ``dbc.common.tomlfile`` (size cap, nesting depth, integers
within the float range), and every number must lie in its physically
sensible range (``RANGES``): a value that is a valid float but breaks the
physics - a 1e300 Nm motor, a 1e-200 m wheel - is refused, not simulated.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, get_type_hints

from dbc.common.errors import OpenerError
from dbc.common.tomlfile import brief, check_keys, label, parse_toml, read_capped

DEFAULT_PARAMS = Path(__file__).resolve().parents[1] / "params" / "e4wd_prototype.toml"


class ParameterError(OpenerError, ValueError):
    """A parameter file that cannot be used; the message is one line."""


@dataclass(frozen=True)
class Meta:
    name: str
    version: str


@dataclass(frozen=True)
class VehicleParams:
    mass_kg: float
    drag_coefficient: float
    frontal_area_m2: float
    rolling_resistance: float
    wheel_radius_m: float
    wheel_inertia_kgm2: float
    air_density_kgm3: float
    gravity_ms2: float


@dataclass(frozen=True)
class DrivelineParams:
    i_tr: float
    i_df: float
    eta_tr: float
    eta_df: float
    gear_inertia_kgm2: float
    torque_time_constant_s: float

    @property
    def ratio(self) -> float:
        return self.i_tr * self.i_df

    @property
    def eta_pt(self) -> float:
        return self.eta_tr * self.eta_df


@dataclass(frozen=True)
class PMSMParams:
    peak_torque_nm: float
    rated_power_w: float
    max_speed_rpm: float
    taper_start_rpm: float
    nominal_dc_voltage_v: float
    rotor_inertia_kgm2: float
    torque_constant_nm_per_a: float
    remanence_coeff_per_k: float
    phase_resistance_ohm: float
    copper_coeff_per_k: float
    no_load_fw_speed_rad_s: float
    fw_torque_factor: float
    fw_characteristic_current_a: float
    hysteresis_loss_w_per_rad_s: float
    eddy_loss_w_per_rad2_s2: float
    friction_loss_w_per_rad_s: float
    windage_loss_w_per_rad3_s3: float
    iron_loss_rotor_share: float
    inverter_standby_w: float
    inverter_switching_w_per_a: float
    inverter_resistance_ohm: float
    inverter_current_limit_a: float


@dataclass(frozen=True)
class BatteryParams:
    capacity_ah: float
    cells_in_series: int
    internal_resistance_ohm: float
    initial_soc: float
    ocv_soc: tuple[float, ...]
    ocv_cell_v: tuple[float, ...]
    limit_soc: tuple[float, ...]
    discharge_limit_w: tuple[float, ...]
    charge_limit_w: tuple[float, ...]
    auxiliary_power_w: float


@dataclass(frozen=True)
class ClutchParams:
    sync_torque_nm: float
    sync_speed_gain_per_s: float
    sync_tolerance_rad_s: float
    sync_settle_time_s: float
    engage_time_s: float
    disengage_time_s: float
    sync_power_w: float = 0.0


@dataclass(frozen=True)
class EspHevParams:
    max_brake_decel_ms2: float
    blend_decel_ms2: tuple[float, ...]
    blend_regen_ms2: tuple[float, ...]
    fade_out_speed_kmh: tuple[float, ...]
    both_motors_recuperate: bool


@dataclass(frozen=True)
class ThermalParams:
    stator_heat_capacity_j_per_k: float
    rotor_heat_capacity_j_per_k: float
    coolant_heat_capacity_j_per_k: float
    stator_to_coolant_w_per_k: float
    rotor_to_stator_w_per_k: float
    rotor_to_coolant_w_per_k: float
    radiator_w_per_k: float
    fan_w_per_k: float
    fan_on_c: float
    fan_full_c: float
    ambient_c: float
    initial_stator_c: float
    initial_rotor_c: float
    initial_coolant_c: float


@dataclass(frozen=True)
class PlantParams:
    meta: Meta
    vehicle: VehicleParams
    driveline: DrivelineParams
    pmsm: PMSMParams
    battery: BatteryParams
    clutch: ClutchParams
    esp_hev: EspHevParams
    thermal: ThermalParams
    source: str = "<built-in>"
    digest: str = ""

    def replace(self, **sections: Any) -> PlantParams:
        """Copy with whole sections or ``section__key=value`` overrides."""
        changes: dict[str, Any] = {}
        for key, value in sections.items():
            if "__" in key:
                sec, _, name = key.partition("__")
                base = changes.get(sec, getattr(self, sec))
                changes[sec] = dataclasses.replace(base, **{name: value})
            else:
                changes[key] = value
        return dataclasses.replace(self, **changes)


_SECTIONS = {f.name: f.type for f in fields(PlantParams) if f.name not in ("source", "digest")}

# Everything physical with a size must be > 0; these may be zero (a loss term a
# user switches off), and these may have any sign (temperatures, coefficients).
_MAY_BE_ZERO = {
    "auxiliary_power_w", "iron_loss_rotor_share", "friction_loss_w_per_rad_s",
    "windage_loss_w_per_rad3_s3", "eddy_loss_w_per_rad2_s2", "hysteresis_loss_w_per_rad_s",
    "inverter_resistance_ohm", "inverter_standby_w", "inverter_switching_w_per_a",
    "gear_inertia_kgm2", "fw_torque_factor", "rotor_to_coolant_w_per_k", "fan_w_per_k", "sync_power_w",
}
_ANY_SIGN = {
    "remanence_coeff_per_k", "ambient_c", "initial_stator_c", "initial_rotor_c",
    "initial_coolant_c", "fan_on_c", "fan_full_c",
}
_FRACTIONS = {"eta_tr", "eta_df", "initial_soc", "iron_loss_rotor_share", "fw_torque_factor"}

# The physically sensible range [low, high] of every number (of each element of a list),
# beyond which the file is refused. About 10x the shipped value either way, rounded;
# tighter where the physics bounds it: efficiencies and shares within [0.1, 1] or [0, 1],
# SOC within [0, 1], temperatures of a road vehicle, a cell voltage of any battery
# chemistry, and the clutch's speed-loop gain at most 1/tick (100 /s: the explicit
# speed loop overshoots beyond). Generous on purpose: a design study may go far from
# the prototype; the ranges only stop values no vehicle has (a 1e300 Nm motor).
MAX_TABLE_POINTS = 1000   # points of a characteristic (OCV, limits, blending): the shipped ones have 3-12
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "vehicle": {
        "mass_kg": (200.0, 25000.0),             # shipped 2100
        "drag_coefficient": (0.03, 3.0),         # 0.31
        "frontal_area_m2": (0.25, 25.0),         # 2.53
        "rolling_resistance": (0.001, 0.1),      # 0.0105
        "wheel_radius_m": (0.05, 3.0),           # 0.32
        "wheel_inertia_kgm2": (0.1, 20.0),       # 1.1
        "air_density_kgm3": (0.1, 3.0),          # 1.20 (sea level 1.2, 5000 m 0.7)
        "gravity_ms2": (1.0, 100.0),             # 9.81
    },
    "driveline": {
        "i_tr": (0.25, 30.0),                    # 2.84
        "i_df": (0.3, 30.0),                     # 3.00
        "eta_tr": (0.1, 1.0),                    # 0.955
        "eta_df": (0.1, 1.0),                    # 0.98
        "gear_inertia_kgm2": (0.0, 0.1),         # 0.008
        "torque_time_constant_s": (0.002, 0.2),  # 0.020
    },
    "pmsm": {
        "peak_torque_nm": (20.0, 2500.0),        # 210
        "rated_power_w": (5e3, 5e5),             # 50 000
        "max_speed_rpm": (1000.0, 100000.0),     # 10 000
        "taper_start_rpm": (500.0, 100000.0),    # 9600
        "nominal_dc_voltage_v": (30.0, 3000.0),  # 305
        "rotor_inertia_kgm2": (0.004, 0.5),      # 0.045
        "torque_constant_nm_per_a": (0.05, 10.0),  # 0.72
        "remanence_coeff_per_k": (-0.01, 0.01),  # -0.0010 (NdFeB -0.12 %/K, ferrite -0.2 %/K)
        "phase_resistance_ohm": (0.003, 0.3),    # 0.030
        "copper_coeff_per_k": (0.0004, 0.04),    # 0.00393
        "no_load_fw_speed_rad_s": (40.0, 5000.0),  # 430
        "fw_torque_factor": (0.0, 1.0),          # 0.43 (and below 1)
        "fw_characteristic_current_a": (15.0, 1500.0),  # 150
        "hysteresis_loss_w_per_rad_s": (0.0, 6.0),     # 0.60
        "eddy_loss_w_per_rad2_s2": (0.0, 8e-3),        # 8e-4
        "friction_loss_w_per_rad_s": (0.0, 0.8),       # 0.08
        "windage_loss_w_per_rad3_s3": (0.0, 2e-6),     # 2e-7
        "iron_loss_rotor_share": (0.0, 1.0),     # 0.30
        "inverter_standby_w": (0.0, 1000.0),     # 100
        "inverter_switching_w_per_a": (0.0, 20.0),  # 2.0
        "inverter_resistance_ohm": (0.0, 0.02),  # 0.002
        "inverter_current_limit_a": (10.0, 5000.0),  # 305
    },
    "battery": {
        "capacity_ah": (10.0, 1500.0),           # 131
        "cells_in_series": (8, 1000),            # 82
        "internal_resistance_ohm": (0.01, 1.1),  # 0.110
        "initial_soc": (0.0, 1.0),               # 0.80
        "ocv_soc": (0.0, 1.0),                   # 0 .. 1
        "ocv_cell_v": (0.5, 5.0),                # 3.30 .. 4.15 (NiMH 1.2 V to Li-ion 4.4 V)
        "limit_soc": (0.0, 1.0),                 # 0 .. 1
        "discharge_limit_w": (0.0, 1.2e6),       # up to 120 kW
        "charge_limit_w": (0.0, 6e5),            # up to 60 kW
        "auxiliary_power_w": (0.0, 20000.0),     # 0 (ch. 3/4 count traction only; HVAC up to ~10 kW)
    },
    "clutch": {
        "sync_torque_nm": (3.5, 350.0),          # 35
        "sync_speed_gain_per_s": (2.5, 100.0),   # 25; 100 = 1/tick
        "sync_tolerance_rad_s": (0.8, 80.0),     # 8
        "sync_settle_time_s": (0.01, 1.0),       # 0.10
        "engage_time_s": (0.035, 3.5),           # 0.35
        "disengage_time_s": (0.01, 1.0),         # 0.10
        "sync_power_w": (0.0, 50000.0),          # 0 (the synchronisation-sensitivity study's knob)
    },
    "esp_hev": {
        "max_brake_decel_ms2": (1.0, 20.0),      # 10 (2 g: beyond any tyre on a road)
        "blend_decel_ms2": (0.0, 20.0),          # 0, 1, 3
        "blend_regen_ms2": (0.0, 20.0),          # 0, 1, 0
        "fade_out_speed_kmh": (0.0, 250.0),      # 8, 20
    },
    "thermal": {
        "stator_heat_capacity_j_per_k": (600.0, 60000.0),     # 6000
        "rotor_heat_capacity_j_per_k": (300.0, 30000.0),      # 3000
        "coolant_heat_capacity_j_per_k": (1400.0, 140000.0),  # 14 000
        "stator_to_coolant_w_per_k": (2.8, 280.0),  # 28
        "rotor_to_stator_w_per_k": (0.7, 70.0),     # 7
        "rotor_to_coolant_w_per_k": (0.0, 20.0),    # 2
        "radiator_w_per_k": (9.0, 900.0),           # 90
        "fan_w_per_k": (0.0, 3500.0),               # 350
        "fan_on_c": (-50.0, 200.0),                 # 45
        "fan_full_c": (-50.0, 200.0),               # 55
        "ambient_c": (-50.0, 60.0),                 # 25 (the extremes of weather on earth)
        "initial_stator_c": (-50.0, 200.0),         # 25
        "initial_rotor_c": (-50.0, 200.0),          # 25
        "initial_coolant_c": (-50.0, 200.0),        # 25
    },
}
MAX_TEXT_CHARS = 200      # [meta] name and version: the shipped ones have 5-24 characters


def _convert(where: str, key: str, value: Any, typ: Any) -> Any:
    if typ is str:
        if not isinstance(value, str):
            raise ParameterError(f"{where}.{key}: expected a string, got {brief(value)}")
        if len(value) > MAX_TEXT_CHARS or not value.isprintable():
            raise ParameterError(f"{where}.{key}: expected one printable line of at most {MAX_TEXT_CHARS} characters")
        return value
    if typ is bool:
        if not isinstance(value, bool):
            raise ParameterError(f"{where}.{key}: expected true or false, got {brief(value)}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ParameterError(f"{where}.{key}: expected a positive integer, got {brief(value)}")
        return value
    if getattr(typ, "__origin__", None) is tuple:
        if not isinstance(value, list) or not value:
            raise ParameterError(f"{where}.{key}: expected a non-empty list of numbers")
        if len(value) > MAX_TABLE_POINTS:
            raise ParameterError(f"{where}.{key}: {len(value)} values, at most {MAX_TABLE_POINTS}")
        return tuple(_convert(where, f"{key}[{i}]", v, float) for i, v in enumerate(value))
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"{where}.{key}: expected a number, got {brief(value)}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond the float range (a dict not read by load_params)
            raise ParameterError(f"{where}.{key}: must be finite, got an integer of {len(str(abs(value)))} digits") from None
        if not math.isfinite(value):
            raise ParameterError(f"{where}.{key}: must be finite, got {value!r}")
        return value
    raise TypeError(typ)  # a programming error in this module, not user input


def _check_section(where: str, obj: Any) -> None:
    ranges = RANGES[where]
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, float) and f.name not in _ANY_SIGN:
            if f.name in _MAY_BE_ZERO:
                if v < 0:
                    raise ParameterError(f"{where}.{f.name}: must be >= 0, got {v}")
            elif v <= 0:
                raise ParameterError(f"{where}.{f.name}: must be > 0, got {v}")
            if f.name in _FRACTIONS and v > 1.0:
                raise ParameterError(f"{where}.{f.name}: must lie in [0, 1], got {v}")
        if isinstance(v, bool) or f.name not in ranges:
            continue
        lo, hi = ranges[f.name]
        for i, x in enumerate(v if isinstance(v, tuple) else (v,)):
            if not lo <= x <= hi:
                name = f"{f.name}[{i}]" if isinstance(v, tuple) else f.name
                raise ParameterError(f"{where}.{name}: {x:g} is outside the sensible range [{lo:g}, {hi:g}]")


def _strictly_increasing(where: str, key: str, xs: tuple[float, ...]) -> None:
    if any(b <= a for a, b in itertools.pairwise(xs)):
        raise ParameterError(f"{where}.{key}: must be strictly increasing")


def _check_consistency(p: PlantParams) -> None:
    b = p.battery
    for axis, table in (("ocv_soc", ("ocv_cell_v",)), ("limit_soc", ("discharge_limit_w", "charge_limit_w"))):
        xs = getattr(b, axis)
        _strictly_increasing("battery", axis, xs)
        if xs[0] > 0.0 or xs[-1] < 1.0:
            raise ParameterError(f"battery.{axis}: must cover SOC 0 to 1")
        for t in table:
            if len(getattr(b, t)) != len(xs):
                raise ParameterError(f"battery.{t}: has {len(getattr(b, t))} values, battery.{axis} has {len(xs)}")
    _strictly_increasing("battery", "ocv_cell_v", b.ocv_cell_v)
    e = p.esp_hev
    _strictly_increasing("esp_hev", "blend_decel_ms2", e.blend_decel_ms2)
    if len(e.blend_regen_ms2) != len(e.blend_decel_ms2):
        raise ParameterError("esp_hev.blend_regen_ms2: must have as many values as esp_hev.blend_decel_ms2")
    if any(r < 0 or r > d + 1e-12 for r, d in zip(e.blend_regen_ms2, e.blend_decel_ms2)):
        raise ParameterError("esp_hev.blend_regen_ms2: recuperation must lie between 0 and the requested deceleration")
    if len(e.fade_out_speed_kmh) != 2 or e.fade_out_speed_kmh[0] >= e.fade_out_speed_kmh[1]:
        raise ParameterError("esp_hev.fade_out_speed_kmh: expected [low, high] with low < high")
    m = p.pmsm
    if m.taper_start_rpm >= m.max_speed_rpm:
        raise ParameterError("pmsm.taper_start_rpm: must be below pmsm.max_speed_rpm")
    if m.fw_torque_factor >= 1.0:
        raise ParameterError("pmsm.fw_torque_factor: must be below 1")
    th = p.thermal
    if th.fan_full_c <= th.fan_on_c:
        raise ParameterError("thermal.fan_full_c: must be above thermal.fan_on_c")


def params_from_dict(data: dict[str, Any], source: str = "<dict>", digest: str = "") -> PlantParams:
    if not isinstance(data, dict):
        raise ParameterError(f"{source}: not a table of sections")
    unknown = sorted(set(data) - set(_SECTIONS), key=str)
    if unknown:
        raise ParameterError(f"{source}: unknown section [{label(unknown[0])}] (sections: {', '.join(_SECTIONS)})")
    built: dict[str, Any] = {}
    section_types = get_type_hints(PlantParams)
    for name in _SECTIONS:
        cls = section_types[name]
        if name not in data:
            raise ParameterError(f"{source}: missing section [{name}]")
        table = data[name]
        if not isinstance(table, dict):
            raise ParameterError(f"{source}: [{name}] is not a table")
        hints = get_type_hints(cls)
        names = [f.name for f in fields(cls)]
        check_keys(table, names, name, ParameterError, source)
        kwargs = {}
        # A key added after 1.0.0 has a default that leaves the plant as it was: older files load.
        optional = {f.name for f in fields(cls) if f.default is not dataclasses.MISSING}
        for key in names:
            if key not in table:
                if key in optional:
                    continue
                raise ParameterError(f"{source}: missing key {name}.{key}")
            try:
                kwargs[key] = _convert(name, key, table[key], hints[key])
            except ParameterError as exc:
                raise ParameterError(f"{source}: {exc}") from None
        obj = cls(**kwargs)
        if name != "meta":
            try:
                _check_section(name, obj)
            except ParameterError as exc:
                raise ParameterError(f"{source}: {exc}") from None
        built[name] = obj
    params = PlantParams(**built, source=source, digest=digest)
    try:
        _check_consistency(params)
    except ParameterError as exc:
        raise ParameterError(f"{source}: {exc}") from None
    return params


def load_params(path: str | Path | None = None) -> PlantParams:
    """Load and validate a plant parameter file (the shipped prototype by default)."""
    path = Path(path) if path is not None else DEFAULT_PARAMS
    raw = read_capped(path, "parameter file", ParameterError)
    data = parse_toml(raw, str(path), ParameterError)
    digest = hashlib.sha256(raw).hexdigest()[:16]
    return params_from_dict(data, source=str(path), digest=digest)
