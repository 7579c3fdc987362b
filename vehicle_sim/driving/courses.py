"""Test-track courses (thesis ch. 5): roads described along distance.

A course is curvature κ (1/m) and grade (%) per metre of road, built from a
TOML file of segments - straights (``length_m``) and curves (``radius_m``,
``angle_deg``, ``turn``), each with a ``grade_pct`` - plus the driver's limits
on it (straight-line speed, lateral acceleration, how hard it speeds up and
brakes). Curvature is blended over ``transition_m`` (a clothoid's linear
ramp, approximately) and grade over ``grade_blend_m`` (vertical curves), so
that neither jumps from one metre to the next.

Shipped: ``1`` (fast, radii 54-100 m) and ``2`` (tight, mountain pass); see
vehicle_sim/data/courses/. ``--course-file FILE`` takes a user's own.

The driver's plan (``speed_plan``): the speed a driver would like at each
metre - the straight-line limit, or √(a_lat / |κ|) in a curve - limited by
how hard it brakes for what comes and how hard it speeds up out of what was,
from standstill at the start to standstill at the end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dbc.common.errors import OpenerError
from dbc.common.tomlfile import brief, check_keys, load_toml
from vehicle_sim.driving.driver import ornstein_uhlenbeck

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "courses"
BUILTIN = {"1": "course1.toml", "2": "course2.toml"}
DS = 1.0  # m: the course's own resolution

MIN_RADIUS_M = 5.0
MAX_GRADE_PCT = 30.0
# A course file's caps (it is read through dbc.common.tomlfile: size, nesting, integer range).
# The shipped courses are 1.48 and 2.49 km of 19 and 41 segments; a course is one array
# element per metre, so its length bounds what loading it allocates (and the driver's
# plan, a Python loop over the metres).
MAX_COURSE_M = 100_000.0   # 100 km: 40x course 2, longer than any test track
MAX_SEGMENTS = 2_000         # 50x course 2; 2000 segments take ~60 kB of the 256 KiB a TOML file may have
MAX_TEXT_CHARS = 200       # name, description
_COURSE_KEYS = ("name", "description", "straight_limit_kmh", "lateral_accel_ms2", "accel_ms2", "decel_ms2",
                "transition_m", "grade_blend_m", "segment")
_SEGMENT_KEYS = ("length_m", "radius_m", "angle_deg", "turn", "grade_pct")


class CourseError(OpenerError, ValueError):
    """A course that cannot be used; the message is one line."""


@dataclass(frozen=True)
class DriverLimits:
    straight_limit_kmh: float
    lateral_accel_ms2: float
    accel_ms2: float
    decel_ms2: float


@dataclass(frozen=True)
class Course:
    name: str
    curvature: np.ndarray      # 1/m at each metre, signed (+ left)
    grade_pct: np.ndarray      # % at each metre
    limits: DriverLimits
    description: str = ""
    source: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def length_m(self) -> float:
        return (len(self.curvature) - 1) * DS

    @property
    def s(self) -> np.ndarray:
        return np.arange(len(self.curvature)) * DS

    @property
    def min_radius_m(self) -> float:
        k = np.abs(self.curvature).max()
        return 1.0 / k if k > 0 else math.inf

    def elevation_m(self) -> np.ndarray:
        g = self.grade_pct / 100.0
        return np.concatenate([[0.0], np.cumsum(0.5 * (g[1:] + g[:-1]) * DS)])

    def layout_xy(self) -> tuple[np.ndarray, np.ndarray]:
        """The course seen from above (for plots): heading is the integral of κ."""
        heading = np.concatenate([[0.0], np.cumsum(0.5 * (self.curvature[1:] + self.curvature[:-1]) * DS)])
        return (np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1]) * DS)]),
                np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1]) * DS)]))

    def grade_at(self, x: float) -> float:
        i = x / DS
        n = len(self.grade_pct) - 1
        if i <= 0.0:
            return float(self.grade_pct[0])
        if i >= n:
            return float(self.grade_pct[n])
        j = int(i)
        f = i - j
        return float(self.grade_pct[j] * (1.0 - f) + self.grade_pct[j + 1] * f)


def _blend(x: np.ndarray, width_m: float) -> np.ndarray:
    """Moving average over ``width_m`` (edges held): a step becomes a linear ramp."""
    w = int(round(width_m / DS))
    if w < 2:
        return x
    pad = np.concatenate([np.full(w, x[0]), x, np.full(w, x[-1])])
    kernel = np.ones(w) / w
    return np.convolve(pad, kernel, mode="same")[w:-w]


def _num(seg: dict, key: str, where: str, lo: float, hi: float, default=None) -> float:
    v = seg.get(key, default)
    if v is None:
        raise CourseError(f"{where}: missing {key}")
    try:
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    except OverflowError:  # an integer beyond the float range
        ok = False
    if not ok:
        raise CourseError(f"{where}: {key} must be a number, got {brief(v)}")
    if not (lo <= v <= hi):
        raise CourseError(f"{where}: {key} = {v:g} is outside [{lo:g}, {hi:g}]")
    return float(v)


def _text(doc: dict, key: str, where: str) -> str:
    v = doc.get(key, "")
    if not isinstance(v, str) or len(v) > MAX_TEXT_CHARS or not v.isprintable():
        raise CourseError(f"{where}: {key} must be one line of text (at most {MAX_TEXT_CHARS} characters), "
                          f"got {brief(v)}")
    return v


def _keys(table: dict, allowed: tuple[str, ...], where: str) -> None:
    check_keys(table, allowed, "", CourseError, where)


def load_course_file(path: str | Path) -> Course:
    path = Path(path)
    doc = load_toml(path, "course", CourseError, invalid="not a TOML course file")
    where = str(path)
    _keys(doc, _COURSE_KEYS, where)
    segs = doc.get("segment")
    if not isinstance(segs, list) or not segs:
        raise CourseError(f"{path}: no [[segment]] entries")
    if len(segs) > MAX_SEGMENTS:
        raise CourseError(f"{path}: {len(segs)} segments, at most {MAX_SEGMENTS}")
    name, description = _text(doc, "name", where), _text(doc, "description", where)
    limits = DriverLimits(
        _num(doc, "straight_limit_kmh", where, 5.0, 250.0),
        _num(doc, "lateral_accel_ms2", where, 0.5, 12.0),
        _num(doc, "accel_ms2", where, 0.2, 6.0),
        _num(doc, "decel_ms2", where, 0.2, 9.5),
    )
    transition = _num(doc, "transition_m", where, 0.0, 200.0, 20.0)
    grade_blend = _num(doc, "grade_blend_m", where, 0.0, 500.0, 30.0)
    kappa: list[np.ndarray] = []
    grade: list[np.ndarray] = []
    total = 0
    for i, seg in enumerate(segs, 1):
        w = f"{path}: segment {i}"
        if not isinstance(seg, dict):
            raise CourseError(f"{w}: not a table")
        _keys(seg, _SEGMENT_KEYS, w)
        g = _num(seg, "grade_pct", w, -MAX_GRADE_PCT, MAX_GRADE_PCT, 0.0)
        if "length_m" in seg and "radius_m" in seg:
            raise CourseError(f"{w}: give length_m (a straight) or radius_m and angle_deg (a curve), not both")
        if "radius_m" in seg:
            r = _num(seg, "radius_m", w, MIN_RADIUS_M, 1e5)
            a = _num(seg, "angle_deg", w, 1.0, 360.0)
            turn = seg.get("turn", "left")
            if turn not in ("left", "right"):
                raise CourseError(f"{w}: turn must be left or right, got {brief(turn)}")
            n = max(1, int(round(r * math.radians(a) / DS)))
            curv = (1.0 if turn == "left" else -1.0) / r
        else:
            for k in ("angle_deg", "turn"):
                if k in seg:
                    raise CourseError(f"{w}: {k} belongs to a curve (radius_m); a straight has length_m only")
            n = max(1, int(round(_num(seg, "length_m", w, 1.0, 1e5) / DS)))
            curv = 0.0
        total += n
        if total * DS > MAX_COURSE_M:
            raise CourseError(f"{w}: the course is longer than {MAX_COURSE_M / 1000:g} km")
        kappa.append(np.full(n, curv) if curv else np.zeros(n))
        grade.append(np.full(n, g))
    kap = _blend(np.concatenate(kappa + [np.zeros(1)]), transition)
    gr = _blend(np.concatenate(grade + [grade[-1][-1:]]), grade_blend)
    return Course(name or path.stem, kap, gr, limits, description, str(path))


def get_course(name: str) -> Course:
    key = str(name).strip().lower().removeprefix("course")
    if key not in BUILTIN:
        raise CourseError(f"unknown course '{name}' (known: {', '.join(BUILTIN)}; or give --course-file FILE)")
    return load_course_file(DATA_DIR / BUILTIN[key])


def speed_plan(course: Course, limits: DriverLimits | None = None, factor: np.ndarray | None = None) -> np.ndarray:
    """The driver's wanted speed (m/s) at each metre of ``course``.

    ``factor`` (per metre) scales the wanted speed before the braking and
    acceleration limits apply - a driver slower or faster in some sections."""
    lim = limits or course.limits
    with np.errstate(divide="ignore"):
        v = np.minimum(lim.straight_limit_kmh / 3.6, np.sqrt(lim.lateral_accel_ms2 / np.abs(course.curvature)))
    if factor is not None:
        v = v * factor
    v[0] = v[-1] = 0.0
    two_a, two_d = 2.0 * lim.accel_ms2 * DS, 2.0 * lim.decel_ms2 * DS
    v2 = v * v
    for i in range(len(v2) - 2, -1, -1):      # brake in time for what comes
        v2[i] = min(v2[i], v2[i + 1] + two_d)
    for i in range(1, len(v2)):               # speed up no harder than accel_ms2
        v2[i] = min(v2[i], v2[i - 1] + two_a)
    return np.sqrt(v2)


def plan_duration_s(v_plan: np.ndarray) -> float:
    vm = 0.5 * (v_plan[1:] + v_plan[:-1])
    return float(np.sum(DS / np.maximum(vm, 0.05)))


@dataclass(frozen=True)
class TrackVariation:
    """Seeded human variation between runs on a course (thesis ch. 5: "the driver
    may speed up too slowly, in some cases braking is applied too hard, or even
    the starting time does not fit").

    Per run: a late start (uniform up to ``start_delay_s``); the lateral-
    acceleration limit, how hard it speeds up and how hard it brakes, each scaled
    by a log-normal factor; a slowly wandering speed offset along the road
    (Ornstein-Uhlenbeck over distance); and a Poisson number of hesitations - a
    section driven clearly slower than planned (the outliers ch. 5 excludes)."""

    seed: int = 0
    start_delay_s: float = 3.0
    lateral_sigma: float = 0.05
    accel_sigma: float = 0.08
    decel_sigma: float = 0.08
    speed_offset_sigma: float = 0.03
    speed_offset_length_m: float = 200.0
    hesitations_per_run: float = 0.7
    hesitation_length_m: tuple[float, float] = (60.0, 180.0)
    hesitation_factor: tuple[float, float] = (0.72, 0.88)

    @classmethod
    def none(cls) -> TrackVariation:
        return cls(0, 0.0, 0.0, 0.0, 0.0, 0.0, 200.0, 0.0)

    def realise(self, course: Course) -> RunPlan:
        rng = np.random.default_rng(self.seed)
        lim = course.limits
        delay = float(rng.uniform(0.0, self.start_delay_s)) if self.start_delay_s > 0 else 0.0
        lognormal = lambda sigma: float(np.exp(rng.normal(0.0, sigma))) if sigma > 0 else 1.0  # noqa: E731
        run_lim = replace(lim, lateral_accel_ms2=lim.lateral_accel_ms2 * lognormal(self.lateral_sigma),
                          accel_ms2=lim.accel_ms2 * lognormal(self.accel_sigma),
                          decel_ms2=lim.decel_ms2 * lognormal(self.decel_sigma))
        n = len(course.curvature)
        factor = np.ones(n)
        if self.speed_offset_sigma > 0:   # wandering along the road, not in time
            factor += ornstein_uhlenbeck(rng, n, self.speed_offset_sigma, math.exp(-DS / self.speed_offset_length_m))
        events = []
        for _ in range(int(rng.poisson(self.hesitations_per_run)) if self.hesitations_per_run > 0 else 0):
            length = rng.uniform(*self.hesitation_length_m)
            start = rng.uniform(0.05, 0.95) * course.length_m - length / 2
            f = rng.uniform(*self.hesitation_factor)
            i0, i1 = max(0, int(start / DS)), min(n, int((start + length) / DS))
            factor[i0:i1] *= f
            events.append((round(i0 * DS), round(i1 * DS), round(float(f), 3)))
        v = speed_plan(course, run_lim, factor)
        return RunPlan(v, delay, run_lim, tuple(events))


@dataclass(frozen=True)
class RunPlan:
    v_plan: np.ndarray            # m/s at each metre
    start_delay_s: float
    limits: DriverLimits
    hesitations: tuple[tuple[int, int, float], ...]   # (from m, to m, speed factor)


@dataclass(frozen=True)
class CourseRun:
    """One drive of a course by one (seeded) driver: what the plant process drives
    instead of a time-based cycle. ``time_limit_s`` ends a run early (``--duration``)."""

    course: Course
    variation: TrackVariation
    time_limit_s: float | None = None

    @property
    def name(self) -> str:
        return self.course.name

    @property
    def plan(self) -> RunPlan:
        return self.variation.realise(self.course)

    @property
    def duration_s(self) -> float:
        """The planned duration (the run's own is known when it has been driven)."""
        planned = plan_duration_s(speed_plan(self.course)) + self.variation.start_delay_s / 2
        return min(planned, self.time_limit_s) if self.time_limit_s else planned

    @property
    def distance_km(self) -> float:
        return self.course.length_m / 1000.0

    stand_in_for = ""

    @property
    def description(self) -> str:
        return self.course.description

    def truncated(self, duration_s: float) -> CourseRun:
        if not duration_s > 0:  # also NaN
            raise CourseError(f"{self.name}: duration must be > 0 s, got {duration_s:g}")
        return replace(self, time_limit_s=duration_s)
