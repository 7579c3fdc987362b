"""ECU calibration: what the energy manager knows, kept out of its code.

Two files, loaded and validated at start-up; the ECU never runs on a half-read
calibration:

* ``ecu.toml`` (hand-calibrated): the active strategy, the benchmark designs
  (time hysteresis ΔT, threshold hysteresis α/β, ...), the pedal map,
  derating, battery margins, the thermal observer's parameters (eq. 4.6).
* ``motor_map.npz`` (generated from a plant parameter file; its tables, threshold
  line and envelope are read and checked by ``motor_map``).

Every problem is a ``CalibrationError`` whose message is one line naming the
file and what is wrong. ``ecu.toml`` is read through ``dbc.common.tomlfile`` (size
cap, nesting depth, integers within the float range); every table's keys are
checked (a misspelt key is refused, never ignored: in ``[supervision]`` it
would silently drop a safety check) and every number must lie in its sensible
range (the ``number`` calls below: about 10x the shipped value either way,
tighter where the physics bounds it).
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dbc.common.tomlfile import brief, label, load_toml
from firmware_py.core import predictor
from firmware_py.core.calfile import CalibrationError, allowed_keys, number
from firmware_py.core.motor_map import MotorMap, load_motor_map
from firmware_py.core.signals import INPUT_FIELDS

CAL_DIR = Path(__file__).parent.parent / "cal"
DEFAULT_ECU = CAL_DIR / "ecu.toml"


# -- designs ----------------------------------------------------------------------
@dataclass(frozen=True)
class Design:
    """One torque-split design (a benchmark of thesis §3.2 / appendix B)."""

    name: str
    kind: str                 # optimal | suboptimal | constant | time | threshold | threshold_time | predictive
    description: str = ""
    u_f: float = 0.5          # constant designs
    dt_s: float = 0.0         # minimum time between switches (time hysteresis)
    alpha_nm: float = 0.0     # threshold hysteresis half-width at n = 0 (eq. 3.6/3.7)
    beta_nm: float = 0.0      # ... at n = n_max
    horizon_s: float = 0.0    # predictive: the prediction interval N (§3.3)


KINDS = ("optimal", "suboptimal", "constant", "time", "threshold", "threshold_time", "predictive", "thermal")


@dataclass(frozen=True)
class PedalMap:
    pedal_pct: tuple[float, ...]
    torque_fraction: tuple[float, ...]


@dataclass(frozen=True)
class Derating:
    stator_start_c: float     # full torque below
    stator_zero_c: float      # no torque above


@dataclass(frozen=True)
class ObserverParams:
    alpha_per_s: float
    beta_c_per_ws: float
    gamma_per_s: float
    delta_per_s: float
    rotor_front_c: float
    rotor_rear_c: float
    correction_gain_per_s: float
    plausible_min_c: float
    plausible_max_c: float
    max_rate_c_per_s: float
    max_deviation_k: float
    stuck_time_s: float


@dataclass(frozen=True)
class BatteryCal:
    power_margin: float        # fraction of the BMS limit the ECU plans to use
    efficiency_guess: float    # motor+inverter efficiency used to turn power limits into torque


@dataclass(frozen=True)
class SupervisionCal:
    miss_periods: float
    fail_periods: float
    recover_periods: float
    safe_stop_ramp_s: float
    recover_ramp_s: float
    safe_stop: tuple[str, ...]
    substitute: tuple[str, ...]
    substitutes: dict[str, float]
    plausible: dict[str, tuple[float, float]]


@dataclass(frozen=True)
class EcuCalibration:
    name: str
    version: str
    strategy: str
    designs: dict[str, Design]
    pedal: PedalMap
    derating: Derating
    observer: ObserverParams
    battery: BatteryCal
    both_motors_recuperate: bool
    supervision: SupervisionCal
    source: str = ""


@dataclass(frozen=True)
class Calibration:
    ecu: EcuCalibration
    motor_map: MotorMap
    predictors: Any = None     # predictor.PredictorSet, where the file exists (predictive designs need it)

    def design(self, name: str | None = None) -> Design:
        key = (name or self.ecu.strategy)
        d = self.ecu.designs.get(key) or self.ecu.designs.get(key.upper())
        if d is None:
            raise CalibrationError(
                f"{self.ecu.source}: unknown strategy '{key}' (designs: {', '.join(self.ecu.designs)})")
        return d


# -- ecu.toml -----------------------------------------------------------------------
# What each table of ecu.toml may hold; [designs] is open (its keys are the design names),
# each design's keys depend on its kind.
_ECU_TABLES: dict[str, tuple[str, ...] | None] = {
    "meta": ("name", "version"),
    "strategy": ("active", "both_motors_recuperate"),
    "designs": None,
    "pedal": ("pedal_pct", "torque_fraction"),
    "derating": ("stator_start_c", "stator_zero_c"),
    "observer": ("alpha_per_s", "beta_c_per_ws", "gamma_per_s", "delta_per_s", "rotor_front_c", "rotor_rear_c",
                 "correction_gain_per_s", "plausible_min_c", "plausible_max_c", "max_rate_c_per_s",
                 "max_deviation_k", "stuck_time_s"),
    "battery": ("power_margin", "efficiency_guess"),
    "supervision": ("miss_periods", "fail_periods", "recover_periods", "safe_stop_ramp_s", "recover_ramp_s",
                    "safe_stop", "substitute", "substitutes", "plausible"),
}
_DESIGN_KEYS = {"optimal": (), "suboptimal": (), "constant": ("u_f",), "time": ("dt_s",),
                "threshold": ("alpha_nm", "beta_nm"), "threshold_time": ("alpha_nm", "beta_nm", "dt_s"),
                "predictive": ("horizon_s",), "thermal": ()}
# The input signals a frame carries (the DBC's signal names = the Inputs fields): what
# [supervision.plausible] and [supervision.substitutes] may name. The last three Inputs
# fields come from the supervision itself, not from a frame.
SIGNALS = tuple(n for n in INPUT_FIELDS if n not in ("supervision_mode", "front_stator_valid", "rear_stator_valid"))
MAX_DESIGNS = 256          # designs in one file: the shipped one has 25
MAX_LIST_POINTS = 1000     # points of the pedal map: the shipped one has 3
MAX_MESSAGES = 64          # names in safe_stop / substitute: the DBC has 10 input messages
MAX_TEXT_CHARS = 200       # a meta field or a design's description: the shipped ones are < 80
MAX_SIGNAL_ABS = 1e6       # a plausible bound or a substitute: beyond the physical range of every DBC signal
# A design name is a --strategy value and a column of every report: a letter or digit, then
# letters, digits, '_' or '-' (BM13T, PRED4, THERMAL).
# -- the safety envelope ------------------------------------------------------------
# What no calibration may cross, whoever writes it: this loader for a file, the XCP slave
# (firmware_py/xcp/image.py) for a write into the running ECU. Each bound keeps one property
# of the car; the shipped calibration lies inside every one (tests/firmware/test_envelope.py).
#
# Input supervision: how long a lost input is driven on and how fast the torque then goes.
# With the shipped 3 / 10 periods and 0.1 s, a lost 10 ms pedal frame stops the car's
# torque within 0.2 s; the hard limits allow at most 0.4 s (20 periods + 0.2 s): a
# calibration may tighten supervision, never turn it into a 19 s coast on a stale pedal.
MISS_PERIODS_MAX = 5.0
FAIL_PERIODS_MAX = 20.0
SAFE_STOP_RAMP_MAX_S = 0.2
RECOVER_RAMP_MIN_S = 0.1       # torque back after recovery: a ramp, never a step
# Stator derating must reach zero torque by class N insulation's 200 degC, over a band of at
# least 5 K (a narrower one is a torque step at one temperature).
DERATING_ZERO_MAX_C = 200.0
DERATING_BAND_MIN_K = 5.0
# The pedal map: no torque at 0 % pedal, never less torque for more pedal, and at most twice
# the pedal's share (a small pedal travel never asks for the full torque). Not "strictly
# rising": the shipped map has a 0-2 % dead band of zero torque, which is the safe side.
PEDAL_MAX_GAIN = 2.0
# The physical range of each sensed input signal: what its DBC signal can carry
# (dbc/opener.dbc's [min|max]; tests/firmware/test_envelope.py compares). A plausible range
# wider than it is no check at all.
SENSOR_RANGES: dict[str, tuple[float, float]] = {
    "accel_pedal_pct": (0.0, 102.375), "brake_pedal_pct": (0.0, 102.375), "vehicle_speed_kmh": (0.0, 655.35),
    "road_grade_pct": (-40.96, 40.94), "ambient_c": (-40.0, 62.3),
    "front_speed_rpm": (-16384.0, 16383.5), "rear_speed_rpm": (-16384.0, 16383.5),
    "front_torque_nm": (-409.6, 409.55), "rear_torque_nm": (-409.6, 409.55),
    "front_dc_current_a": (-819.2, 819.1), "rear_dc_current_a": (-819.2, 819.1),
    "front_motor_state": (0.0, 15.0), "rear_motor_state": (0.0, 15.0),
    "front_stator_c": (-50.0, 359.4), "front_rotor_c": (-50.0, 359.4),
    "rear_stator_c": (-50.0, 359.4), "rear_rotor_c": (-50.0, 359.4),
    "battery_voltage_v": (0.0, 409.4), "battery_current_a": (-1638.4, 1638.3), "battery_soc_pct": (0.0, 102.2),
    "discharge_limit_kw": (0.0, 204.7), "charge_limit_kw": (0.0, 204.7), "clutch_state": (0.0, 7.0),
    "rear_clutch_closed": (0.0, 1.0), "brake_decel_request_ms2": (0.0, 10.22), "regen_request_nm": (-819.2, 819.1),
    "friction_brake_active": (0.0, 1.0),
}
STATOR_RANGE_C = SENSOR_RANGES["front_stator_c"]


def pedal_violation(px: Sequence[float], py: Sequence[float]) -> str | None:
    """Why a pedal map (axis %, torque fractions) is outside the envelope, or None."""
    if py[0] != 0.0:
        return "pedal.torque_fraction: must be 0 at 0 % pedal (no torque without the accelerator)"
    if any(b < a for a, b in itertools.pairwise(py)):
        return "pedal.torque_fraction: must never fall as the pedal rises"
    for p, y in zip(px, py):
        if not 0.0 <= y <= min(1.0, PEDAL_MAX_GAIN * p / 100.0):
            return (f"pedal.torque_fraction: {y:g} at {p:g} % pedal is above {PEDAL_MAX_GAIN:g} x the pedal's share "
                    "(and 1)")
    return None


def derating_violation(start: float, zero: float) -> str | None:
    if zero - start < DERATING_BAND_MIN_K:
        return f"derating.stator_zero_c must be at least {DERATING_BAND_MIN_K:g} K above derating.stator_start_c"
    if zero > DERATING_ZERO_MAX_C:
        return f"derating.stator_zero_c must be at most {DERATING_ZERO_MAX_C:g} degC"
    return None


def plausible_violation(sig: str, lo: float, hi: float) -> str | None:
    phys = SENSOR_RANGES.get(sig)
    if phys is not None and (lo < phys[0] or hi > phys[1]):
        return (f"supervision.plausible.{sig}: [{lo:g}, {hi:g}] is wider than the signal's physical range "
                f"[{phys[0]:g}, {phys[1]:g}]")
    return None


_DESIGN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}")
_MESSAGE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")


def _table(src: str, data: dict[str, Any], key: str) -> dict[str, Any]:
    t = data.get(key)
    if t is None:
        raise CalibrationError(f"{src}: missing section [{key}]")
    if not isinstance(t, dict):
        raise CalibrationError(f"{src}: [{key}] is not a table")
    return t


def _text(src: str, where: str, table: dict[str, Any], key: str, default: str = "") -> str:
    v = table.get(key, default)
    if not isinstance(v, str) or len(v) > MAX_TEXT_CHARS or not v.isprintable():
        raise CalibrationError(f"{src}: {where}.{key}: expected one line of text (at most {MAX_TEXT_CHARS} "
                               f"characters), got {brief(v)}")
    return v


def _list(src: str, where: str, table: dict[str, Any], key: str, lo: float | None = None,
          hi: float | None = None) -> tuple[float, ...]:
    v = table.get(key)
    if not isinstance(v, list) or len(v) < 2:
        raise CalibrationError(f"{src}: {where}.{key}: expected a list of at least two numbers")
    if len(v) > MAX_LIST_POINTS:
        raise CalibrationError(f"{src}: {where}.{key}: {len(v)} values, at most {MAX_LIST_POINTS}")
    return tuple(number(src, where, {f"{key}[{i}]": x}, f"{key}[{i}]", lo, hi) for i, x in enumerate(v))


def parse_ecu(data: dict[str, Any], src: str) -> EcuCalibration:
    if not isinstance(data, dict):
        raise CalibrationError(f"{src}: not a table of sections")
    for k in _ECU_TABLES:
        _table(src, data, k)
    for k in data:
        if k not in _ECU_TABLES:
            raise CalibrationError(f"{src}: unknown section [{label(k)}] (sections: {', '.join(_ECU_TABLES)})")
    for k, allowed in _ECU_TABLES.items():
        if allowed is not None and isinstance(data.get(k), dict):
            allowed_keys(src, k, data[k], allowed)
    meta = _table(src, data, "meta")
    strat = _table(src, data, "strategy")
    name = strat.get("active")
    if not isinstance(name, str) or not name:
        raise CalibrationError(f"{src}: strategy.active: expected a design name")
    both = strat.get("both_motors_recuperate", False)
    if not isinstance(both, bool):
        raise CalibrationError(f"{src}: strategy.both_motors_recuperate: expected true or false")
    designs_t = _table(src, data, "designs")
    if len(designs_t) > MAX_DESIGNS:
        raise CalibrationError(f"{src}: [designs]: {len(designs_t)} designs, at most {MAX_DESIGNS}")
    designs: dict[str, Design] = {}
    for dname, d in designs_t.items():
        if not _DESIGN_NAME.fullmatch(dname):
            raise CalibrationError(f"{src}: designs.{label(dname)}: a design name is a letter or digit, then "
                                   "letters, digits, '_' or '-' (at most 32)")
        where = f"designs.{dname}"
        if not isinstance(d, dict):
            raise CalibrationError(f"{src}: [{where}] is not a table")
        kind = d.get("kind")
        if not isinstance(kind, str) or kind not in KINDS:
            raise CalibrationError(f"{src}: {where}.kind: expected one of {', '.join(KINDS)}, got {brief(kind)}")
        allowed_keys(src, where, d, ("kind", "description", *_DESIGN_KEYS[kind]))
        kw: dict[str, Any] = {"name": dname, "kind": kind, "description": _text(src, where, d, "description")}
        if kind == "constant":
            kw["u_f"] = number(src, where, d, "u_f", 0.0, 1.0)
        if kind in ("time", "threshold_time"):
            kw["dt_s"] = number(src, where, d, "dt_s", 0.0, 600.0)          # shipped 0-30 s
        if kind in ("threshold", "threshold_time"):
            kw["alpha_nm"] = number(src, where, d, "alpha_nm", 0.0, 500.0)  # shipped 0-40 Nm; M_2EM peaks at 420
            kw["beta_nm"] = number(src, where, d, "beta_nm", 0.0, 500.0)
        if kind == "predictive":
            kw["horizon_s"] = number(src, where, d, "horizon_s", 0.0, 60.0, lo_open=True)  # shipped 2-6 s
        designs[dname] = Design(**kw)
    if name not in designs:
        raise CalibrationError(f"{src}: strategy.active: {brief(name)} is not among the designs")
    ped = _table(src, data, "pedal")
    px, py = _list(src, "pedal", ped, "pedal_pct"), _list(src, "pedal", ped, "torque_fraction")
    if len(px) != len(py):
        raise CalibrationError(f"{src}: pedal.torque_fraction: has {len(py)} values, pedal.pedal_pct has {len(px)}")
    if any(b <= a for a, b in itertools.pairwise(px)):
        raise CalibrationError(f"{src}: pedal.pedal_pct: must be strictly increasing")
    if px[0] > 0.0 or px[-1] < 100.0:
        raise CalibrationError(f"{src}: pedal.pedal_pct: must cover 0 to 100 %")
    if px[0] < 0.0 or px[-1] > 100.0:
        raise CalibrationError(f"{src}: pedal.pedal_pct: must lie within 0 to 100 %")
    if any(not 0.0 <= y <= 1.0 for y in py) or any(b < a for a, b in itertools.pairwise(py)):
        raise CalibrationError(f"{src}: pedal.torque_fraction: must rise monotonically within [0, 1]")
    why = pedal_violation(px, py)
    if why:
        raise CalibrationError(f"{src}: {why}")
    der = _table(src, data, "derating")
    # Stator temperatures: the thesis's machines run from -40 °C; class N insulation ends at 200 °C.
    d0 = number(src, "derating", der, "stator_start_c", -40.0, 250.0)
    d1 = number(src, "derating", der, "stator_zero_c", -40.0, 250.0)
    if d1 <= d0:
        raise CalibrationError(f"{src}: derating.stator_zero_c: must be above derating.stator_start_c")
    why = derating_violation(d0, d1)
    if why:
        raise CalibrationError(f"{src}: {why}")
    obs = _table(src, data, "observer")
    o = ObserverParams(
        alpha_per_s=number(src, "observer", obs, "alpha_per_s", 0.0, 0.05, lo_open=True),        # 3.85e-3
        beta_c_per_ws=number(src, "observer", obs, "beta_c_per_ws", 0.0, 2e-4),                 # 1.375e-5
        gamma_per_s=number(src, "observer", obs, "gamma_per_s", 0.0, 0.5, lo_open=True),        # 0.03
        delta_per_s=number(src, "observer", obs, "delta_per_s", 0.0, 1.0),                      # 0.07
        rotor_front_c=number(src, "observer", obs, "rotor_front_c", -40.0, 250.0),              # 60
        rotor_rear_c=number(src, "observer", obs, "rotor_rear_c", -40.0, 250.0),                # 60
        correction_gain_per_s=number(src, "observer", obs, "correction_gain_per_s", 0.0, 1.0),  # 0.02
        plausible_min_c=number(src, "observer", obs, "plausible_min_c", -100.0, 400.0),         # -40
        plausible_max_c=number(src, "observer", obs, "plausible_max_c", -100.0, 400.0),         # 200
        max_rate_c_per_s=number(src, "observer", obs, "max_rate_c_per_s", 0.0, 100.0, lo_open=True),  # 5
        max_deviation_k=number(src, "observer", obs, "max_deviation_k", 0.0, 250.0, lo_open=True),    # 25
        stuck_time_s=number(src, "observer", obs, "stuck_time_s", 0.0, 3600.0, lo_open=True),        # 60
    )
    if o.plausible_max_c <= o.plausible_min_c:
        raise CalibrationError(f"{src}: observer.plausible_max_c: must be above observer.plausible_min_c")
    if o.plausible_min_c < STATOR_RANGE_C[0] or o.plausible_max_c > STATOR_RANGE_C[1]:
        raise CalibrationError(f"{src}: observer.plausible_min_c/max_c: wider than the stator sensor's physical range "
                               f"[{STATOR_RANGE_C[0]:g}, {STATOR_RANGE_C[1]:g}]")
    bat = _table(src, data, "battery")
    b = BatteryCal(power_margin=number(src, "battery", bat, "power_margin", 0.1, 1.0),          # 0.95
                   efficiency_guess=number(src, "battery", bat, "efficiency_guess", 0.1, 1.0))  # 0.90
    return EcuCalibration(
        name=_text(src, "meta", meta, "name"), version=_text(src, "meta", meta, "version"), strategy=name,
        designs=designs, pedal=PedalMap(px, py), derating=Derating(d0, d1), observer=o, battery=b,
        both_motors_recuperate=both, supervision=_parse_supervision(src, data), source=src,
    )


def _names(src: str, where: str, table: dict[str, Any], key: str) -> tuple[str, ...]:
    v = table.get(key)
    if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
        raise CalibrationError(f"{src}: {where}.{key}: expected a list of message names")
    if len(v) > MAX_MESSAGES:
        raise CalibrationError(f"{src}: {where}.{key}: {len(v)} names, at most {MAX_MESSAGES}")
    for x in v:
        if not _MESSAGE_NAME.fullmatch(x):
            raise CalibrationError(f"{src}: {where}.{key}: {brief(x)} is not a message name")
    if len(set(v)) != len(v):
        raise CalibrationError(f"{src}: {where}.{key}: '{next(x for x in v if v.count(x) > 1)}' appears twice")
    return tuple(v)


def _signal_table(src: str, sup: dict[str, Any], key: str) -> dict[str, Any]:
    t = sup.get(key, {})
    if not isinstance(t, dict):
        raise CalibrationError(f"{src}: [supervision.{key}] is not a table")
    for k in t:
        if k not in SIGNALS:
            raise CalibrationError(f"{src}: supervision.{key}: unknown signal {brief(k)} "
                                   f"(input signals: {', '.join(SIGNALS)})")
    return t


def _parse_supervision(src: str, data: dict[str, Any]) -> SupervisionCal:
    sup = _table(src, data, "supervision")
    # In periods of each message's DBC cycle time: shipped 3 / 10 / 20.
    miss = number(src, "supervision", sup, "miss_periods", 1.0, MISS_PERIODS_MAX)
    fail = number(src, "supervision", sup, "fail_periods", 1.0, FAIL_PERIODS_MAX)
    if fail <= miss:
        raise CalibrationError(f"{src}: supervision.fail_periods: must be above supervision.miss_periods")
    safe, subst = _names(src, "supervision", sup, "safe_stop"), _names(src, "supervision", sup, "substitute")
    both = set(safe) & set(subst)
    if both:
        raise CalibrationError(f"{src}: supervision: '{sorted(both)[0]}' is both safe_stop and substitute")
    pl_t = _signal_table(src, sup, "plausible")
    plausible = {}
    for k in pl_t:
        rng = _list(src, "supervision.plausible", pl_t, k, -MAX_SIGNAL_ABS, MAX_SIGNAL_ABS)
        if len(rng) != 2 or rng[1] <= rng[0]:
            raise CalibrationError(f"{src}: supervision.plausible.{k}: expected [min, max] with min < max")
        why = plausible_violation(k, *rng)
        if why:
            raise CalibrationError(f"{src}: {why}")
        plausible[k] = rng
    subs_t = _signal_table(src, sup, "substitutes")
    subs = {k: number(src, "supervision.substitutes", subs_t, k, -MAX_SIGNAL_ABS, MAX_SIGNAL_ABS) for k in subs_t}
    for k, v in subs.items():
        if k in plausible and not plausible[k][0] <= v <= plausible[k][1]:
            raise CalibrationError(f"{src}: supervision.substitutes.{k}: {v:g} is outside its own plausible range "
                                   f"[{plausible[k][0]:g}, {plausible[k][1]:g}]")
    return SupervisionCal(
        miss_periods=miss, fail_periods=fail,
        recover_periods=number(src, "supervision", sup, "recover_periods", 1.0, 1000.0),
        safe_stop_ramp_s=number(src, "supervision", sup, "safe_stop_ramp_s", 0.0, SAFE_STOP_RAMP_MAX_S, lo_open=True),  # 0.1
        recover_ramp_s=number(src, "supervision", sup, "recover_ramp_s", RECOVER_RAMP_MIN_S, 10.0),                  # 0.5
        safe_stop=safe, substitute=subst, substitutes=subs, plausible=plausible,
    )


def load_ecu(path: str | Path | None = None) -> EcuCalibration:
    path = Path(path) if path is not None else DEFAULT_ECU
    return parse_ecu(load_toml(path, "calibration file", CalibrationError), str(path))


def load_calibration(ecu_path: str | Path | None = None, map_path: str | Path | None = None,
                     predictor_path: str | Path | None = None) -> Calibration:
    """The files, validated; raises CalibrationError with a one-line message.

    The switch predictor's weights (``predictor.npz``) are optional: without
    them every design but the predictive ones runs; a path given must load."""
    ecu, mm = load_ecu(ecu_path), load_motor_map(map_path)
    if predictor_path is None and not predictor.DEFAULT_PATH.exists():
        return Calibration(ecu, mm)
    return Calibration(ecu, mm, predictor.load_predictors(predictor_path))
