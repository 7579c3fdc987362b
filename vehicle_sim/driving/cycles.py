"""Driving cycles: the shipped ones, user CSV files, and resampling to the step.

A cycle is a speed trace over time with an optional road-grade trace. Files
are CSV with a header row ``time_s,speed_kmh[,grade_pct]``; lines starting with
``#`` are comments (the shipped files carry their source and licence there).

Shipped cycles (see vehicle_sim/data/cycles/SOURCES.md):

* ``nedc``  - generated here from the regulation's breakpoints (UNECE R83
  annex 4a: 4 x ECE-15 of 195 s + EUDC of 400 s = 1180 s).
* ``ftp75`` - UDDS (1369 s) + 600 s hot soak + the first 505 s of UDDS again
  (2474 s). The soak is simulated as 600 s at standstill: the car is parked,
  draws nothing (no auxiliaries, as in the thesis) and its motors cool down.
  Time-based metrics (switches/s) use the full 2474 s, as the thesis's 2477 s do.
* ``udds``, ``hwfet``, ``us06``, ``wltc3b`` - EPA / UNECE traces at 1 Hz.
* ``artemis-urban``, ``artemis-rural``, ``artemis-motorway130`` - public
  stand-ins for the thesis's proprietary AVL Urban, Extraurban and Highway
  cycles, with synthetic grade profiles (the AVL cycles had altitude).
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbc.common.errors import OpenerError
from dbc.common.units import TICK_S

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "cycles"

# Sanity bounds for user cycles: beyond these a trace is a typo, not a drive.
MAX_SPEED_KMH = 250.0
MAX_ACCEL_MS2 = 6.0      # no road car sustains more in a 1 s step
MAX_DECEL_MS2 = 9.5      # ~ full braking on dry asphalt
MAX_GRADE_PCT = 30.0
# Caps on a cycle file, so that reading it and running it stay bounded whatever it holds.
# The longest shipped cycle is FTP-75 (2474 s; its file, UDDS, has 1370 rows at 1 Hz,
# the largest file 19 kB); the runner resamples every cycle at the 10 ms tick.
MAX_CYCLE_S = 86_400.0          # 24 h: 35x FTP-75; 8.6 M ticks of 10 ms at most
MAX_CYCLE_ROWS = 1_000_000      # data rows: 24 h at 10 Hz is 864 000
MAX_CYCLE_BYTES = 32 << 20      # 32 MiB: 1.7 M rows of 'ssss.ss,vvv.vv,g.gg'; read through this cap
MAX_LINE_CHARS = 1024           # one line (so one CSV field): a row of three numbers needs < 100
_DATA_LINE = re.compile(r"^[ \t]*[^#\s]", re.M)   # a line that is neither blank nor a comment


class CycleError(OpenerError, ValueError):
    """A cycle that cannot be used; the message is one line."""


@dataclass(frozen=True)
class Cycle:
    name: str
    time_s: np.ndarray
    speed_kmh: np.ndarray
    grade_pct: np.ndarray
    description: str = ""
    source: str = ""
    stand_in_for: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def distance_km(self) -> float:
        return float(np.trapezoid(self.speed_kmh / 3.6, self.time_s) / 1000.0)

    @property
    def max_speed_kmh(self) -> float:
        return float(self.speed_kmh.max())

    def truncated(self, duration_s: float) -> Cycle:
        """The first ``duration_s`` seconds of the cycle (interpolated at the cut)."""
        if not duration_s > 0:  # also NaN
            raise CycleError(f"{self.name}: duration must be > 0 s, got {duration_s:g}")
        t_end = self.time_s[0] + duration_s
        if t_end >= self.time_s[-1]:
            return self
        keep = self.time_s < t_end
        t = np.append(self.time_s[keep], t_end)
        v = np.append(self.speed_kmh[keep], np.interp(t_end, self.time_s, self.speed_kmh))
        g = np.append(self.grade_pct[keep], np.interp(t_end, self.time_s, self.grade_pct))
        return Cycle(f"{self.name}", t, v, g, self.description, self.source, self.stand_in_for,
                     self.notes + (f"first {duration_s:g} s",))

    def repeated(self, times: int) -> Cycle:
        """The cycle driven ``times`` times back to back (a longer warm-up for thermal runs)."""
        if times < 1:
            raise CycleError(f"{self.name}: repeat count must be >= 1, got {times}")
        if self.duration_s * times > MAX_CYCLE_S:
            raise CycleError(f"{self.name}: {times} repeats last longer than {MAX_CYCLE_S:g} s")
        if times == 1:
            return self
        d = self.duration_s
        ts = [self.time_s] + [self.time_s[1:] + i * d for i in range(1, times)]
        vs = [self.speed_kmh] + [self.speed_kmh[1:]] * (times - 1)
        gs = [self.grade_pct] + [self.grade_pct[1:]] * (times - 1)
        return Cycle(self.name, np.concatenate(ts), np.concatenate(vs), np.concatenate(gs),
                     self.description, self.source, self.stand_in_for, self.notes + (f"x{times}",))

    def resample(self, dt: float = TICK_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, v in m/s, grade in %) on a fixed grid of step dt, by linear interpolation."""
        n = int(round(self.duration_s / dt)) + 1
        t = self.time_s[0] + np.arange(n) * dt
        v = np.interp(t, self.time_s, self.speed_kmh) / 3.6
        g = np.interp(t, self.time_s, self.grade_pct)
        return t, v, g


# -- NEDC from the regulation ---------------------------------------------------
# (time s, speed km/h) breakpoints of one ECE-15 elementary urban cycle, UNECE R83
# annex 4a table 1: its 25 operations with their durations (idling 60 s, clutch-
# disengaged decelerations 9 s, gear changes 8 s held at constant speed,
# accelerations 36 s, steady 57 s, decelerations 25 s). Joining the table's speeds
# linearly gives 1018 m per ECE-15 (NEDC 11.03 km); the regulation quotes a
# "theoretical distance" of 1013 m (NEDC 11.007 km), a 0.2 % difference.
ECE15_BREAKPOINTS = (
    (0, 0), (11, 0), (15, 15), (23, 15), (25, 10), (28, 0), (49, 0), (54, 15), (56, 15),
    (61, 32), (85, 32), (93, 10), (96, 0), (117, 0), (122, 15), (124, 15), (133, 35),
    (135, 35), (143, 50), (155, 50), (163, 35), (176, 35), (178, 35), (185, 10), (188, 0),
    (195, 0),
)
# Extra-urban driving cycle, UNECE R83 annex 4a table 2 (400 s).
EUDC_BREAKPOINTS = (
    (0, 0), (20, 0), (25, 15), (27, 15), (36, 35), (38, 35), (46, 50), (48, 50), (61, 70),
    (111, 70), (119, 50), (188, 50), (201, 70), (251, 70), (286, 100), (316, 100),
    (336, 120), (346, 120), (362, 80), (370, 50), (380, 0), (400, 0),
)


def nedc() -> Cycle:
    pts: list[tuple[float, float]] = []
    offset = 0.0
    for _ in range(4):
        for tb, vb in ECE15_BREAKPOINTS:
            if pts and tb == 0:
                continue  # shared end/start point of consecutive parts
            pts.append((offset + tb, vb))
        offset += 195.0
    for tb, vb in EUDC_BREAKPOINTS:
        if tb == 0:
            continue
        pts.append((offset + tb, vb))
    bt = np.array([p[0] for p in pts], dtype=float)
    bv = np.array([p[1] for p in pts], dtype=float)
    t = np.arange(0.0, 1180.0 + 0.5, 1.0)
    v = np.interp(t, bt, bv)
    return Cycle("nedc", t, v, np.zeros_like(t),
                 description="New European Driving Cycle: 4 x ECE-15 + EUDC",
                 source="generated from UNECE Regulation 83 annex 4a, tables 1 and 2")


def ftp75() -> Cycle:
    udds = load_cycle_file(DATA_DIR / "udds.csv", name="udds")
    t_u, v_u = udds.time_s, udds.speed_kmh
    end = float(t_u[-1])  # 1369 s
    soak = 600.0
    hot = t_u <= 505.0
    t = np.concatenate([t_u, end + soak + t_u[hot]])
    # Standstill through the soak: the last UDDS point and the first hot-start point are both 0.
    v = np.concatenate([v_u, v_u[hot]])
    return Cycle("ftp75", t, v, np.zeros_like(t),
                 description="FTP-75: UDDS + 600 s soak at standstill + first 505 s of UDDS",
                 source=udds.source,
                 notes=("soak simulated as 600 s parked at standstill: no energy drawn, motors cool",))


_FILES = {
    "udds": "udds.csv",
    "hwfet": "hwfet.csv",
    "us06": "us06.csv",
    "wltc3b": "wltc3b.csv",
    "artemis-urban": "artemis_urban.csv",
    "artemis-rural": "artemis_rural.csv",
    "artemis-motorway130": "artemis_motorway130.csv",
}
_STAND_INS = {
    "artemis-urban": "AVL Urban",
    "artemis-rural": "AVL Extraurban",
    "artemis-motorway130": "AVL Highway",
}
ALIASES = {"urban": "artemis-urban", "extraurban": "artemis-rural", "highway": "artemis-motorway130",
           "ftp": "ftp75", "ftp-75": "ftp75", "wltc": "wltc3b"}
BUILTIN = ("nedc", "ftp75", "udds", "hwfet", "us06", "wltc3b",
           "artemis-urban", "artemis-rural", "artemis-motorway130")
THESIS_SET = ("nedc", "ftp75", "artemis-urban", "artemis-rural", "artemis-motorway130")


def canonical_name(name: str) -> str:
    key = name.strip().lower().replace("_", "-")
    return ALIASES.get(key, key)


def get_cycle(name: str) -> Cycle:
    """A shipped cycle by name (case-insensitive; aliases urban/extraurban/highway)."""
    key = canonical_name(name)
    if key == "nedc":
        return nedc()
    if key == "ftp75":
        return ftp75()
    if key in _FILES:
        c = load_cycle_file(DATA_DIR / _FILES[key], name=key)
        if key in _STAND_INS:
            c = Cycle(c.name, c.time_s, c.speed_kmh, c.grade_pct, c.description, c.source,
                      _STAND_INS[key], c.notes)
        return c
    raise CycleError(f"unknown cycle '{name}' (known: {', '.join(BUILTIN)}; or give --cycle-file FILE)")


def list_cycles() -> list[Cycle]:
    return [get_cycle(n) for n in BUILTIN]


def _read_text(path: Path, label: str) -> str:
    """The file's text, read through MAX_CYCLE_BYTES (never whole, whatever its size)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CYCLE_BYTES + 1)
    except FileNotFoundError:
        raise CycleError(f"{label}: no such cycle file") from None
    except OSError as exc:
        raise CycleError(f"{label}: cannot read cycle file ({exc})") from None
    if len(raw) > MAX_CYCLE_BYTES:
        raise CycleError(f"{label}: cycle file larger than {MAX_CYCLE_BYTES} bytes (at most {MAX_CYCLE_ROWS} rows, "
                         f"{MAX_CYCLE_S:g} s)")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CycleError(f"{label}: cannot read cycle file ({exc})") from None


def _split(label: str, lineno: int, line: str) -> list[str]:
    if len(line) > MAX_LINE_CHARS:
        raise CycleError(f"{label}: line {lineno}: longer than {MAX_LINE_CHARS} characters")
    if '"' not in line and "\0" not in line:
        return line.split(",")  # what csv makes of a line without quotes, 5x faster
    try:
        return next(csv.reader([line]))
    except (csv.Error, StopIteration) as exc:
        raise CycleError(f"{label}: line {lineno}: not a CSV row ({' '.join(str(exc).split())})") from None


def _show(raw: str) -> str:
    """A field as a message quotes it: at most 40 characters, control characters escaped."""
    raw = raw[:40] + ("..." if len(raw) > 40 else "")
    return raw if raw.isprintable() else repr(raw)[1:-1]


def _number(label: str, lineno: int, field_: str, what: str) -> float:
    try:
        val = float(field_)  # float() ignores surrounding whitespace as strip() does
    except ValueError:
        raw = field_.strip()
        if raw == "":
            raise CycleError(f"{label}: line {lineno}: missing {what}") from None
        raise CycleError(f"{label}: line {lineno}: {what} is not a number: '{_show(raw)}'") from None
    if not math.isfinite(val):
        raise CycleError(f"{label}: line {lineno}: {what} is not finite: '{_show(field_.strip())}'")
    return val


def load_cycle_file(path: str | Path, name: str | None = None) -> Cycle:
    """Load and validate a CSV cycle; a bad file raises CycleError naming file, line and problem.

    Rows are checked as they are read; nothing is allocated beyond the caps above."""
    path = Path(path)
    label = str(path)
    text = _read_text(path, label)
    if text.count("\n") > MAX_CYCLE_ROWS:  # only then count the rows (at C speed), before parsing any
        n = len(_DATA_LINE.findall(text)) - 1
        if n > MAX_CYCLE_ROWS:
            raise CycleError(f"{label}: {n} data rows, at most {MAX_CYCLE_ROWS}")
    lines = text.splitlines()
    src = desc = None
    header = False
    it = iv = 0
    ig: int | None = None
    ncols = 0
    t: list[float] = []
    v: list[float] = []
    g: list[float] = []
    t_prev = v_prev = 0.0
    for lineno, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped[0] == "#":
            c = stripped.lstrip("#").strip()
            if src is None and c.lower().startswith("source:"):
                src = c.split(":", 1)[1].strip()
            if desc is None and c.lower().startswith("cycle:"):
                desc = c.split(":", 1)[1].strip()
            continue
        fields_ = _split(label, lineno, line)
        if not header:
            header = True
            cols = [h.strip().lower() for h in fields_]
            if "time_s" not in cols or "speed_kmh" not in cols:
                raise CycleError(f"{label}: line {lineno}: header must name time_s and speed_kmh, "
                                 f"got {_show(','.join(fields_))}")
            unknown = [c for c in cols if c not in ("time_s", "speed_kmh", "grade_pct")]
            if unknown:
                raise CycleError(f"{label}: line {lineno}: unknown column '{_show(unknown[0])}' "
                                 "(allowed: time_s, speed_kmh, grade_pct)")
            twice = next((c for c in cols if cols.count(c) > 1), None)
            if twice is not None:
                raise CycleError(f"{label}: line {lineno}: column '{twice}' appears twice")
            it, iv = cols.index("time_s"), cols.index("speed_kmh")
            ig = cols.index("grade_pct") if "grade_pct" in cols else None
            ncols = len(cols)
            continue
        if len(t) >= MAX_CYCLE_ROWS:
            raise CycleError(f"{label}: line {lineno}: more than {MAX_CYCLE_ROWS} data rows")
        if len(fields_) != ncols:
            raise CycleError(f"{label}: line {lineno}: expected {ncols} values, got {len(fields_)}")
        tk = _number(label, lineno, fields_[it], "time_s")
        vk = _number(label, lineno, fields_[iv], "speed_kmh")
        gk = 0.0 if ig is None else _number(label, lineno, fields_[ig], "grade_pct")
        if not t and tk < 0:
            raise CycleError(f"{label}: line {lineno}: time_s must start at >= 0, got {tk:g}")
        if tk > MAX_CYCLE_S:
            raise CycleError(f"{label}: line {lineno}: time {tk:g} s beyond {MAX_CYCLE_S:g} s (24 h)")
        if vk < 0:
            raise CycleError(f"{label}: line {lineno}: negative speed {vk:g} km/h")
        if vk > MAX_SPEED_KMH:
            raise CycleError(f"{label}: line {lineno}: speed {vk:g} km/h above {MAX_SPEED_KMH:g} km/h")
        if abs(gk) > MAX_GRADE_PCT:
            raise CycleError(f"{label}: line {lineno}: grade {gk:g} % beyond ±{MAX_GRADE_PCT:g} %")
        if t:
            dt = tk - t_prev
            if dt <= 0:
                raise CycleError(f"{label}: line {lineno}: time not increasing ({t_prev:g} s then {tk:g} s)")
            a = (vk - v_prev) / 3.6 / dt
            if a > MAX_ACCEL_MS2:
                raise CycleError(f"{label}: line {lineno}: acceleration {a:.2f} m/s² above {MAX_ACCEL_MS2:g} m/s²")
            if -a > MAX_DECEL_MS2:
                raise CycleError(f"{label}: line {lineno}: deceleration {-a:.2f} m/s² above {MAX_DECEL_MS2:g} m/s²")
        t.append(tk)
        v.append(vk)
        g.append(gk)
        t_prev, v_prev = tk, vk
    if not header:
        raise CycleError(f"{label}: empty cycle file (expected a header time_s,speed_kmh[,grade_pct])")
    if len(t) < 2:
        raise CycleError(f"{label}: needs at least two data rows, has {len(t)}")
    return Cycle(name or path.stem, np.array(t), np.array(v), np.array(g), description=desc or "",
                 source=src or f"file {label}")
