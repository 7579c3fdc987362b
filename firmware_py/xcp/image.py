"""The ECU's memory image for XCP: every calibration parameter and measurement at a fixed address.

One description (``Layout``), built from the loaded calibration, gives both the
byte image the XCP slave reads and writes (``firmware_py.xcp.slave``) and the A2L
file (``firmware_py.xcp.a2l``), so the two cannot disagree. Its digest is the
A2L's EPK and part of the name GET_ID returns: a master that holds the A2L of
a different calibration (other designs, another grid) sees another name.

Address map (address extension 0, little-endian, byte granularity):

* ``0x0000F000`` EPK: the layout's identifier as ASCII, read-only;
* ``0x00080000`` measurements (``MEAS_BASE``), written after every step:
  u_f, both torque commands, the torque demand, the observer's temperatures,
  modes, switch count, derating, and the inputs they came from;
* ``0x01000000`` calibration segment 0 (``CAL_BASE``), FLOAT64 unless said:
  the active design (UBYTE, a value table of design names), per design its
  α/β (eq. 3.6/3.7), ΔT, constant u_f; the pedal map, derating, the battery
  margins, the thermal observer (eq. 4.6), the input supervision's periods,
  ramps and plausible ranges; the threshold line M_threshold(n) as a CURVE;
  the split tables u_f,opt as 2-D MAPs over (M_2EM, n), one per (V_DC,
  T_stat,f, T_stat,r) grid point, on shared, read-only axes.

The values are the ECU's own: the float64 numbers it computes with, so an
upload of α reads exactly what the step uses and a download changes exactly
what the next step uses. A value is written to the image only whole: bytes of
an element arrive (DOWNLOAD carries at most 6, a FLOAT64 is 8), wait in a
staging copy, and become the calibration only once every byte of the element
is there and the element, with its group (derating start below its end, a
range's min below its max, ...), lies within the limits the A2L declares.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from firmware_py.core import calibration as envelope
from firmware_py.core.calibration import Calibration
from firmware_py.core.motor_map import MotorMap, SplitTable
from firmware_py.core.signals import EcuMode

EPK_ADDR = 0x0000F000
MEAS_BASE = 0x00080000
CAL_BASE = 0x01000000   # above the rest: the split tables make the calibration segment megabytes long
SEGMENT = 0            # the one calibration segment

# A2L data type -> (numpy dtype, struct code, size); all little-endian.
TYPES = {
    "FLOAT64_IEEE": ("<f8", "<d", 8), "FLOAT32_IEEE": ("<f4", "<f", 4),
    "UBYTE": ("<u1", "<B", 1), "UWORD": ("<u2", "<H", 2), "ULONG": ("<u4", "<I", 4), "SBYTE": ("<i1", "<b", 1),
}


@dataclass
class Item:
    """One characteristic (VALUE, CURVE, MAP, AXIS_PTS) or MEASUREMENT of the image."""

    name: str
    kind: str                        # VALUE | CURVE | MAP | AXIS_PTS | MEASUREMENT
    dtype: str                       # A2L data type (TYPES)
    shape: tuple[int, ...]           # () a value; (n,) a curve or axis; (n_x, n_y) a map, y fastest
    unit: str
    lo: float
    hi: float
    description: str
    writable: bool = True
    axes: tuple[str, ...] = ()       # AXIS_PTS names (CURVE: x; MAP: x, y)
    vtab: tuple[str, ...] = ()       # value table (an enumeration's names, index = value)
    group: str = ""                  # items checked together (validators)
    address: int = 0
    initial: np.ndarray | None = field(default=None, repr=False)
    apply: Callable[[EcuBinding, np.ndarray], None] | None = field(default=None, repr=False)

    @property
    def count(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n

    @property
    def esize(self) -> int:
        return TYPES[self.dtype][2]

    @property
    def size(self) -> int:
        return self.count * self.esize

    def element_name(self, i: int) -> str:
        if not self.shape:
            return self.name
        idx = np.unravel_index(i, self.shape)
        return f"{self.name}[{','.join(str(int(j)) for j in idx)}]"


class EcuBinding:
    """What a calibration write reaches: the energy manager and its input supervisor.

    Holds its own copies of everything a write changes (the designs, the split
    tables), so the Calibration the ECU was loaded from stays as read."""

    def __init__(self, em, supervisor=None) -> None:
        self.em = em
        self.supervisor = supervisor
        self.designs = dict(em.cal.ecu.designs)
        mm: MotorMap = em.mm
        self.mm = replace(mm, traction=_copy_table(mm.traction), recuperation=_copy_table(mm.recuperation),
                          threshold_torque_nm=mm.threshold_torque_nm.copy(),
                          threshold_lists=(list(mm.threshold_lists[0]), list(mm.threshold_lists[1])))
        em.mm = self.mm

    def set_design(self, name: str, **kw) -> None:
        d = self.designs[name] = replace(self.designs[name], **kw)
        if self.em.design.name == name:
            self.em.design = d

    def set_supervision(self, **kw) -> None:
        em = self.em
        em.sup = replace(em.sup, **kw)
        if self.supervisor is not None:
            self.supervisor.cal = em.sup
            self.supervisor.plausible = em.sup.plausible


def _copy_table(t: SplitTable) -> SplitTable:
    return replace(t, u_f=t.u_f.copy())


# -- the description ------------------------------------------------------------------
def _scalar(name, value, unit, lo, hi, desc, apply, dtype="FLOAT64_IEEE", group="", vtab=()):
    return Item(name, "VALUE", dtype, (), unit, lo, hi, desc, initial=np.array([value], float), apply=apply,
                group=group, vtab=vtab)


def _slice_setter(tname: str, iv: int, jf: int, jr: int) -> Callable[[EcuBinding, np.ndarray], None]:
    """The apply of one (V_DC, T_stat,f, T_stat,r) slice of a split table."""
    def apply(b: EcuBinding, vals: np.ndarray) -> None:
        _set_slice(b, tname, iv, jf, jr, vals)
    return apply


def _design_items(cal: Calibration, active: str) -> list[Item]:
    names = list(cal.ecu.designs)
    out = [_scalar("strategy.active", names.index(active), "", 0, len(names) - 1,
                   "active torque-split design (ch. 3, appendix B); takes effect at the next step", _set_active,
                   dtype="UBYTE", vtab=tuple(names))]
    for n, d in cal.ecu.designs.items():
        def setter(key, n=n):
            return lambda b, v: b.set_design(n, **{key: float(v[0])})
        if d.kind in ("threshold", "threshold_time"):
            out.append(_scalar(f"{n}.alpha_nm", d.alpha_nm, "Nm", 0.0, 500.0,
                               f"{n}: threshold hysteresis half-width α at n = 0 (eq. 3.6/3.7)", setter("alpha_nm")))
            out.append(_scalar(f"{n}.beta_nm", d.beta_nm, "Nm", 0.0, 500.0,
                               f"{n}: threshold hysteresis half-width β at n = n_max (eq. 3.6/3.7)", setter("beta_nm")))
        if d.kind in ("time", "threshold_time"):
            out.append(_scalar(f"{n}.dt_s", d.dt_s, "s", 0.0, 600.0,
                               f"{n}: time hysteresis ΔT, the least time between two switches (fig. 3.4)", setter("dt_s")))
        if d.kind == "constant":
            out.append(_scalar(f"{n}.u_f", d.u_f, "-", 0.0, 1.0, f"{n}: constant split factor u_f (eq. 3.1)",
                               setter("u_f")))
    return out


def _set_active(b: EcuBinding, v: np.ndarray) -> None:
    d = b.designs[list(b.designs)[int(v[0])]]
    em = b.em
    if d.kind == "predictive":
        net = em.cal.predictors.network(d.horizon_s)
        em.predict = lambda x, now, to_two, _f=net.delta_p: _f(x)
    em.design = d


def check_active(b: EcuBinding, v: np.ndarray) -> str | None:
    """A design the ECU can run: a predictive one needs the switch predictor's weights."""
    d = b.designs[list(b.designs)[int(v[0])]]
    if d.kind == "predictive" and b.em.cal.predictors is None:
        return f"design {d.name} needs the switch predictor's weights, which this ECU has not loaded"
    return None


def _calibration_items(cal: Calibration, active: str) -> list[Item]:
    e = cal.ecu
    items = _design_items(cal, active)
    px, py = e.pedal.pedal_pct, e.pedal.torque_fraction
    items.append(Item("pedal.pedal_pct", "AXIS_PTS", "FLOAT64_IEEE", (len(px),), "%", 0.0, 100.0,
                      "pedal map axis: accelerator travel", writable=False, initial=np.array(px)))
    items.append(Item("pedal.torque_fraction", "CURVE", "FLOAT64_IEEE", (len(py),), "-", 0.0, 1.0,
                      "pedal map: share of the available torque demanded (rises with the pedal)", axes=("pedal.pedal_pct",),
                      group="pedal", initial=np.array(py), apply=lambda b, v: setattr(b.em, "pedal_y", tuple(float(x) for x in v))))

    def derate(key):
        return lambda b, v: setattr(b.em, "derating", replace(b.em.derating, **{key: float(v[0])}))
    zmax = envelope.DERATING_ZERO_MAX_C
    items += [_scalar("derating.stator_start_c", e.derating.stator_start_c, "degC", -40.0, zmax - envelope.DERATING_BAND_MIN_K,
                      "stator derating: full torque below", derate("stator_start_c"), group="derating"),
              _scalar("derating.stator_zero_c", e.derating.stator_zero_c, "degC", -40.0, zmax,
                      f"stator derating: no torque above (at least {envelope.DERATING_BAND_MIN_K:g} K above "
                      "stator_start_c; safety envelope)", derate("stator_zero_c"), group="derating"),
              _scalar("battery.power_margin", e.battery.power_margin, "-", 0.1, 1.0,
                      "share of the BMS power limits the EM plans to use", lambda b, v: setattr(b.em, "margin", float(v[0]))),
              _scalar("battery.efficiency_guess", e.battery.efficiency_guess, "-", 0.1, 1.0,
                      "motor+inverter efficiency turning the BMS power limits into torque",
                      lambda b, v: setattr(b.em, "eta_guess", float(v[0])))]
    o = e.observer
    obs_ranges = {"alpha_per_s": (1e-9, 0.05, "1/s", "α of eq. 4.6: stator heat-up rate"),
                  "beta_c_per_ws": (0.0, 2e-4, "K/Ws", "β of eq. 4.6: stator temperature rise per loss energy"),
                  "gamma_per_s": (1e-9, 0.5, "1/s", "γ of eq. 4.6: coolant coupling"),
                  "delta_per_s": (0.0, 1.0, "1/s", "δ of eq. 4.6: coolant to ambient"),
                  "rotor_front_c": (-40.0, 250.0, "degC", "front rotor temperature the observer assumes (thesis 4.2.2)"),
                  "rotor_rear_c": (-40.0, 250.0, "degC", "rear rotor temperature the observer assumes"),
                  "correction_gain_per_s": (0.0, 1.0, "1/s", "correction of the estimate by a plausible measurement"),
                  "plausible_min_c": (-100.0, 400.0, "degC", "a stator reading below is implausible"),
                  "plausible_max_c": (-100.0, 400.0, "degC", "a stator reading above is implausible"),
                  "max_rate_c_per_s": (1e-9, 100.0, "K/s", "a stator reading changing faster is implausible"),
                  "max_deviation_k": (1e-9, 250.0, "K", "a stator reading this far from the estimate is implausible"),
                  "stuck_time_s": (1e-9, 3600.0, "s", "a stator reading unchanged this long is stuck")}
    for k, (lo, hi, unit, desc) in obs_ranges.items():
        it = _scalar(f"observer.{k}", getattr(o, k), unit, lo, hi, f"thermal observer: {desc}",
                     lambda b, v, k=k: setattr(b.em, "obs_p", replace(b.em.obs_p, **{k: float(v[0])})),
                     group="observer")
        if k.startswith("plausible_"):
            # The stator sensor's plausibility is the sensor's, not a tuning: narrowed, it fails a
            # good sensor; widened, it passes a broken one. Read-only over XCP (the file sets it).
            it.writable = False
            it.description += " (READ_ONLY: safety envelope)"
        items.append(it)
    s = e.supervision
    # The upper limits are the safety envelope's hard limits (firmware_py/core/calibration.py).
    for k, lo, hi, unit, desc in (("miss_periods", 1.0, envelope.MISS_PERIODS_MAX, "-",
                                   "input missing after this many of its cycle times (degraded)"),
                                  ("fail_periods", 1.0, envelope.FAIL_PERIODS_MAX, "-",
                                   "input failed after this many (above miss_periods)"),
                                  ("recover_periods", 1.0, 1000.0, "-", "input valid again after this many"),
                                  ("safe_stop_ramp_s", 1e-3, envelope.SAFE_STOP_RAMP_MAX_S, "s",
                                   "torque ramp to zero in SAFE_STOP"),
                                  ("recover_ramp_s", envelope.RECOVER_RAMP_MIN_S, 10.0, "s",
                                   "torque ramp back in after recovery")):
        items.append(_scalar(f"supervision.{k}", getattr(s, k), unit, lo, hi, f"input supervision: {desc}",
                             lambda b, v, k=k: b.set_supervision(**{k: float(v[0])}), group="supervision"))
    for sig, (lo, hi) in s.plausible.items():
        phys = envelope.SENSOR_RANGES.get(sig, (-1e6, 1e6))
        for j, end in enumerate(("min", "max")):
            # READ_ONLY: a plausible range narrowed by 0.1 % stops a healthy car (SAFE_STOP), widened
            # it drives on a broken sensor; it is the sensor's, set by the checked file only.
            items.append(Item(f"supervision.plausible.{sig}.{end}", "VALUE", "FLOAT64_IEEE", (), "", phys[0], phys[1],
                              f"input supervision: {sig} is implausible {'below' if j == 0 else 'above'} "
                              "(READ_ONLY: safety envelope)", writable=False,
                              initial=np.array([(lo, hi)[j]], float), group=f"plausible.{sig}"))
    mm = cal.motor_map
    items.append(Item("M_threshold.speed_rpm", "AXIS_PTS", "FLOAT64_IEEE", mm.threshold_speed_rpm.shape, "rpm", 0.0, 20000.0,
                      "threshold line axis: speed n", writable=False, initial=mm.threshold_speed_rpm.astype(float)))
    items.append(Item("M_threshold", "CURVE", "FLOAT64_IEEE", mm.threshold_torque_nm.shape, "Nm", 0.0, 1000.0,
                      "threshold line M_threshold(n) of the suboptimal design (BM2) and the hysteresis bands' centre",
                      axes=("M_threshold.speed_rpm",), initial=mm.threshold_torque_nm.astype(float), apply=_set_threshold))
    for tname, t in (("traction", mm.traction), ("recuperation", mm.recuperation)):
        tax, nax = f"split.{tname}.torque_nm", f"split.{tname}.speed_rpm"
        items.append(Item(tax, "AXIS_PTS", "FLOAT64_IEEE", t.torque_nm.shape, "Nm", -1000.0, 1000.0,
                          f"{tname} split tables' axis: torque demand M_2EM", writable=False, initial=t.torque_nm.astype(float)))
        items.append(Item(nax, "AXIS_PTS", "FLOAT64_IEEE", t.speed_rpm.shape, "rpm", 0.0, 20000.0,
                          f"{tname} split tables' axis: speed n", writable=False, initial=t.speed_rpm.astype(float)))
        for iv, v in enumerate(t.voltage_v):
            for jf, tf in enumerate(t.t_front_c):
                for jr, tr in enumerate(t.t_rear_c):
                    items.append(Item(f"split.{tname}.V{v:g}_Tf{tf:g}_Tr{tr:g}", "MAP", "FLOAT64_IEEE",
                                      t.u_f.shape[:2], "-", 0.0, 1.0,
                                      f"u_f,opt over (M_2EM, n) at V_DC = {v:g} V, T_stat,f = {tf:g} degC, "
                                      f"T_stat,r = {tr:g} degC ({tname}, ch. 3.1)", axes=(tax, nax),
                                      initial=np.ascontiguousarray(t.u_f[:, :, iv, jf, jr]),
                                      apply=_slice_setter(tname, iv, jf, jr)))
    return items


def _set_threshold(b: EcuBinding, v: np.ndarray) -> None:
    mm = b.em.mm
    mm.threshold_torque_nm[:] = v
    mm.threshold_lists[1][:] = [float(x) for x in v]


def _set_slice(b: EcuBinding, tname: str, iv: int, jf: int, jr: int, v: np.ndarray) -> None:
    t: SplitTable = getattr(b.em.mm, tname)
    t.u_f[:, :, iv, jf, jr] = v.reshape(t.u_f.shape[:2])


def _measurement_items() -> list[Item]:
    def m(name, desc, unit="", dtype="FLOAT32_IEEE", lo=-1e6, hi=1e6, vtab=()):
        return Item(name, "MEASUREMENT", dtype, (), unit, lo, hi, desc, writable=False, vtab=vtab)
    modes = tuple(x.name.lower() for x in EcuMode)
    return [
        m("tick", "the 10 ms step this image is of (lock-step: the plant's tick)", dtype="ULONG", lo=0, hi=4294967295),
        m("u_f", "split factor u_f: the front motor's share of the demand (eq. 3.1)", "-", lo=0, hi=1),
        m("torque_cmd_front_nm", "front motor torque command", "Nm", lo=-250, hi=250),
        m("torque_cmd_rear_nm", "rear motor torque command", "Nm", lo=-250, hi=250),
        m("torque_demand_nm", "torque demand M_2EM (pedal map or ESP-hev request)", "Nm", lo=-500, hi=500),
        m("t_stat_front_est_c", "thermal observer (eq. 4.6): front stator estimate", "degC", lo=-40, hi=250),
        m("t_stat_rear_est_c", "thermal observer (eq. 4.6): rear stator estimate", "degC", lo=-40, hi=250),
        m("t_cool_est_c", "thermal observer (eq. 4.6): coolant estimate", "degC", lo=-40, hi=250),
        m("derate_front", "front stator derating factor (1 = full torque)", "-", lo=0, hi=1),
        m("derate_rear", "rear stator derating factor (1 = full torque)", "-", lo=0, hi=1),
        m("switch_count", "mode switches since the run started", dtype="ULONG", lo=0, hi=4294967295),
        m("ecu_mode", "ECU mode (input supervision)", dtype="UBYTE", lo=0, hi=3, vtab=modes),
        m("split_mode", "split mode: 0 one motor (rear), 1 two motors, 2 front only", dtype="UBYTE", lo=0, hi=2,
          vtab=("rear_only", "two_motors", "front_only")),
        m("limit_flags", "what limited the torque: bit 0 envelope, 1 derating, 2 discharge, 3 charge", dtype="UBYTE", lo=0, hi=15),
        m("front_clutch_close", "front dog clutch commanded closed", dtype="UBYTE", lo=0, hi=1),
        m("accel_pedal_pct", "input: accelerator pedal", "%", lo=0, hi=100),
        m("rear_speed_rpm", "input: rear (axle) motor speed n", "rpm", lo=-1000, hi=11000),
        m("battery_voltage_v", "input: DC-link voltage V_DC", "V", lo=0, hi=500),
        m("battery_soc_pct", "input: state of charge", "%", lo=0, hi=100),
        m("front_torque_nm", "input: front motor's delivered torque", "Nm", lo=-250, hi=250),
        m("rear_torque_nm", "input: rear motor's delivered torque", "Nm", lo=-250, hi=250),
    ]


_OUT_FIELDS = ("u_f", "torque_cmd_front_nm", "torque_cmd_rear_nm", "torque_demand_nm", "t_stat_front_est_c",
               "t_stat_rear_est_c", "t_cool_est_c", "derate_front", "derate_rear", "switch_count", "ecu_mode",
               "split_mode", "limit_flags", "front_clutch_close")
_IN_FIELDS = ("accel_pedal_pct", "rear_speed_rpm", "battery_voltage_v", "battery_soc_pct", "front_torque_nm", "rear_torque_nm")


def _place(items: list[Item], base: int) -> int:
    addr = base
    for it in items:
        a = it.esize
        addr = (addr + a - 1) // a * a   # natural alignment
        it.address = addr
        addr += it.size
    return addr


def _cross_checks(group: str, get: Callable[[str], float]) -> str | None:
    """The constraints between values of one group (what calibration.py checks when it loads the file)."""
    if group == "derating":
        return envelope.derating_violation(get("derating.stator_start_c"), get("derating.stator_zero_c"))
    if group == "observer" and get("observer.plausible_max_c") <= get("observer.plausible_min_c"):
        return "observer.plausible_max_c must stay above observer.plausible_min_c"
    if group == "supervision" and get("supervision.fail_periods") <= get("supervision.miss_periods"):
        return "supervision.fail_periods must stay above supervision.miss_periods"
    if group.startswith("plausible."):
        sig = group.removeprefix("plausible.")
        if get(f"supervision.plausible.{sig}.max") <= get(f"supervision.plausible.{sig}.min"):
            return f"supervision.plausible.{sig}: max must stay above min"
    return None


class Layout:
    """The image's description: items at addresses, the initial (reference) bytes, the EPK.

    ``active``: the design the ECU was started with (``--strategy``; default the file's
    strategy.active), the reference page's strategy.active."""

    def __init__(self, cal: Calibration, active: str | None = None) -> None:
        self.cal_items = _calibration_items(cal, cal.design(active).name)
        self.cal_end = _place(self.cal_items, CAL_BASE)
        self.meas_items = _measurement_items()
        self.meas_end = _place(self.meas_items, MEAS_BASE)
        assert self.meas_end <= CAL_BASE, "the measurement segment runs into the calibration segment"
        self.by_name = {it.name: it for it in (*self.cal_items, *self.meas_items)}
        self.reference = bytearray(self.cal_end - CAL_BASE)
        for it in self.cal_items:
            self.reference[it.address - CAL_BASE:it.address - CAL_BASE + it.size] = \
                np.asarray(it.initial, dtype=TYPES[it.dtype][0]).tobytes()
        # The EPK names the structure (names, types, addresses), not the values: a master's A2L fits
        # every calibration with the same items, whatever their numbers.
        h = hashlib.sha256()
        for it in (*self.cal_items, *self.meas_items):
            h.update(f"{it.name}|{it.kind}|{it.dtype}|{it.shape}|{it.address}|{it.lo}|{it.hi}|{it.writable}\n".encode())
        self.epk = f"opener_em_{h.hexdigest()[:12]}"
        self.a2l_name = self.epk       # GET_ID(1): the A2L file name without extension
        # element -> item, for the calibration segment (addresses sorted)
        self._starts = np.array([it.address for it in self.cal_items])
        fmt, pos = "<", 0
        for it in self.meas_items:  # one struct for the whole segment: its pads are the alignment gaps
            fmt += "x" * (it.address - MEAS_BASE - pos) + TYPES[it.dtype][1][1]
            pos = it.address - MEAS_BASE + it.esize
        self._meas = struct.Struct(fmt)

    # -- address lookups ---------------------------------------------------------------
    def cal_item_at(self, addr: int) -> Item | None:
        i = int(np.searchsorted(self._starts, addr, side="right")) - 1
        if i < 0:
            return None
        it = self.cal_items[i]
        return it if addr < it.address + it.size else None

    def value(self, buf, it: Item, base: int = CAL_BASE) -> np.ndarray:
        off = it.address - base
        return np.frombuffer(bytes(buf[off:off + it.size]), dtype=TYPES[it.dtype][0]).astype(float)

    def check_group(self, group: str, buf) -> str | None:
        if group == "pedal":   # the envelope's pedal map, as calibration.py checks a file's
            y = self.value(buf, self.by_name["pedal.torque_fraction"])
            x = self.value(buf, self.by_name["pedal.pedal_pct"])
            return envelope.pedal_violation(x.tolist(), y.tolist())
        return _cross_checks(group, lambda name: float(self.value(buf, self.by_name[name])[0]))

    # -- measurements ------------------------------------------------------------------
    def write_measurements(self, buf: bytearray, tick: int, inp, out) -> None:
        """The measurement segment after a step (``buf`` is the segment, MEAS_BASE at 0)."""
        vals: list[int | float] = [tick & 0xFFFFFFFF]
        vals += [int(getattr(out, k)) if k in ("switch_count", "ecu_mode", "split_mode", "limit_flags",
                                                  "front_clutch_close") else float(getattr(out, k)) for k in _OUT_FIELDS]
        vals += [float(getattr(inp, k)) for k in _IN_FIELDS]
        self._meas.pack_into(buf, 0, *vals)
