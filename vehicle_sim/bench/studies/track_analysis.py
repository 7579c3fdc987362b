"""Distance-based analysis of test-track runs (thesis §5.1-5.2), on any MCAP log.

What it needs from a log are four signals, named by DBC message and signal
(``SIGNALS``; another DBC or other names via ``--dbc`` and ``--signal``):
the vehicle speed, the battery's voltage and current (their product is the
electrical power; positive = drawn from the battery) and the torque split
u_f (a change of u_f is a switch, as in the study's metrics).

Per run (``read_run``): the frames are decoded with the DBC (frames that fail
their E2E check are skipped and counted), each signal is held from one sample
to the next on the T_d = 10 ms grid, the distance is the integral of the
speed, and the time series is converted to distance at D_d (0.5 m by default):
the time at which each D_d was reached, the speed and the energy drawn there.
Time is the simulation's (SIM_Sync ticks x 10 ms) where the log has lock-step
ticks, else the log time.

Per course (``analyse``): over all runs, the mean speed and the standard
deviation at each distance; a run's point more than 2σ off the mean leaves the
corridor, and every D_d interval touching such a point is excluded - its time
and energy replaced by the mean over the same strategy's runs that stayed in
the corridor there (all of them, where none did), so that a section driven
differently does not distort the run's totals (§5.2). With nothing excluded a
run's energy is its time-domain energy (the same samples, re-binned).

Note: with n runs one outlier can be at most (n-1)/√n sample standard
deviations off the mean - below 2 for n < 6. The corridor needs six runs or
more to exclude anything (the thesis's nine per course: 3 strategies x 3).
"""

from __future__ import annotations

import math
import re
import sys
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dbc.common.errors import OpenerError
from dbc.common.units import TICK_S
from dbc.lockstep import read_sync
from vehicle_sim.bench.logs.losses import CounterGaps
from vehicle_sim.bench.logs.mcap_reader import LogError, ReadReport, iter_frames, read_metadata
from vehicle_sim.bench.logs.mcap_schema import RAW_TOPIC
from vehicle_sim.bench.logs.ticks import MAX_GAP_S, MAX_RUN_S, STOP, TICK, TICK_NS, TickClock, completeness
from vehicle_sim.loop.metrics import J_PER_KWH, switch_times

SIGNALS = {
    "speed": ("VEH_Dynamics", "vehicle_speed_kmh"),
    "voltage": ("BMS_Status", "battery_voltage_v"),
    "current": ("BMS_Status", "battery_current_a"),
    "u_f": ("EM_Status", "u_f"),
}
ROLES = {"speed": "vehicle speed (km/h)", "voltage": "battery voltage (V)", "current": "battery current (A)",
         "u_f": "torque split u_f"}
SPEED_SCALE = {"km/h": 1 / 3.6, "m/s": 1.0, "mph": 0.44704}
TD = TICK_S        # s: the time grid (the ECU's step)
DD = 0.5           # m: the distance grid of §5.1

# Limits on what a log can make the analysis allocate (the arrays are sized from them, never
# from a value read from the log unchecked): a run is at most ticks.MAX_RUN_S (6 h) on the clock
# used, cut there with a warning, and its log time may not jump more than ticks.MAX_GAP_S (60 s)
# (lock-step logs use the tick clock, whose gaps are missing ticks: counted and warned as before).
MAX_DISTANCE_POINTS = 1_000_000
"""D_d points of one course analysis (8 MB an array per run): 500 km at the default 0.5 m, 10 km at
the finest --step (0.01 m); a course is 1.5-3 km. More is refused."""


class AnalysisError(OpenerError, ValueError):
    """Logs that cannot be analysed; the message is one line."""


def parse_signal(spec: str) -> tuple[str, tuple[str, str]]:
    """``role=Message.signal`` (``--signal``) -> (role, (message, signal))."""
    role, _, ref = spec.partition("=")
    msg, _, sig = ref.partition(".")
    if role not in SIGNALS or not _dbc_name(msg) or not _dbc_name(sig):
        raise AnalysisError(f"--signal {spec[:200]!r}: expected ROLE=Message.signal with ROLE one of "
                            f"{', '.join(SIGNALS)} and DBC names (letters, digits, _)")
    return role, (msg, sig)


def _dbc_name(name: str) -> bool:
    # DBC names are C identifiers; anything else (a newline, a 100 kB argument) would
    # only come back in an error message
    return 0 < len(name) <= 128 and name.isascii() and name.isidentifier()


@dataclass
class RunLog:
    path: Path
    label: str                 # the strategy (or what the user called the run)
    course: str
    t: np.ndarray              # s, the T_d grid from the log's start
    v: np.ndarray              # m/s
    p: np.ndarray              # W, drawn from the battery
    x: np.ndarray              # m, integral of v
    switch_t: np.ndarray       # s, times u_f changed
    time_source: str
    truncated: str | None = None
    rejected_frames: int = 0
    missing_ticks: int = 0     # lock-step ticks absent from the log (a lossy recorder)
    lacks: str | None = None   # what the log lacks, one line (vehicle_sim.bench.logs.losses), or None
    incomplete: bool = False

    @property
    def energy_kwh(self) -> float:
        """Time-domain energy: Σ P T_d over the whole log."""
        return float(self.p.sum() * TD / J_PER_KWH)

    @property
    def e_cum(self) -> np.ndarray:
        """J drawn up to the start of each grid step (len(t) + 1 values)."""
        return np.concatenate([[0.0], np.cumsum(self.p * TD)])


def _resolve_signals(codec, signals: dict[str, tuple[str, str]]) -> dict[int, list[tuple[str, str]]]:
    """{frame id: [(role, signal)]}; AnalysisError when the DBC lacks any."""
    by_id: dict[int, list[tuple[str, str]]] = defaultdict(list)
    absent = []
    for role, (mname, sname) in signals.items():
        try:
            m = codec[mname]
        except KeyError:
            absent.append(f"{mname}.{sname}")
            continue
        if sname not in m.signal_names:
            absent.append(f"{mname}.{sname}")
            continue
        by_id[m.frame_id].append((role, sname))
    if absent:
        raise AnalysisError(f"the DBC has no {', '.join(absent)} (name others with --signal ROLE=Message.signal)")
    return by_id


def read_run(path: str | Path, codec, signals: dict[str, tuple[str, str]] | None = None, time_source: str = "auto",
             label: str | None = None, topic: str = RAW_TOPIC, warn=None) -> RunLog:
    path = Path(path)
    signals = signals or SIGNALS
    need = _resolve_signals(codec, signals)
    sync = None
    try:
        sync = codec["SIM_Sync"]
    except KeyError:
        pass
    sync_id = sync.frame_id if sync is not None else -1
    rr = ReadReport()
    samples: dict[str, tuple[list, list]] = {r: ([], []) for r in signals}
    tick_t: float | None = None
    clock = TickClock()
    gaps = CounterGaps(codec)   # frames the log lacks, by their counters
    t_sync = 0
    tick_before: tuple = (0, (0, 0))
    frozen: TickClock | None = None   # the clock where the sim time was cut
    rejected = 0
    frames = 0
    t_first: int | None = None
    # Each clock's accepted span, and where it first broke a limit: (why, samples per role
    # before it). Only the clock that is used (known at the end) is cut there.
    lo, hi = [math.inf, math.inf], [-math.inf, -math.inf]
    cut: list[tuple[str, dict[str, int]] | None] = [None, None]
    for t_ns, fid, payload, _ in iter_frames(path, rr, topic):
        frames += 1
        if t_first is None:
            t_first = t_ns
        if fid == sync_id and time_source != "log":
            got = read_sync(codec, payload)
            if got is not None:
                gaps.see(fid, payload, got[0], t_ns)
                t_sync = t_ns
                before = (clock.missing, clock.worst_gap)
                if clock.on_sync(*got) in (TICK, STOP):
                    tick_t = got[0] * TD
                    tick_before = before  # the clock's gaps without this tick (if the sim time is cut at it)
            continue
        gaps.see(fid, payload, None if clock.tick is None else clock.tick + round((t_ns - t_sync) / TICK_NS), t_ns)
        wanted = need.get(fid)
        if wanted is None:
            continue
        m = codec.by_id[fid]
        if m.protected and m.check(payload) is not None:
            rejected += 1          # a corrupted frame: its values cannot be trusted
            continue
        try:
            dec = m.decode(payload)
        except Exception:  # noqa: BLE001 - a frame the DBC cannot decode is a damaged frame
            rejected += 1
            continue
        # Both clocks; which one is used is known at the end (are there ticks?).
        t = ((t_ns - t_first) * 1e-9, 0.0 if tick_t is None else tick_t)
        for c in (0, 1):
            if cut[c] is None:
                tc, lc, hc = t[c], lo[c], hi[c]
                # inside the accepted span (most samples): nothing can jump, _time_jump need not say why
                why = "" if lc <= tc <= hc else _time_jump(c, tc, lc, hc)
                if why:
                    cut[c] = (why, {r: len(ts) for r, (ts, _) in samples.items()})
                    if c == 1:  # the clock as it was before the tick that jumped: a corrupted tick is no ticks missing
                        frozen = replace(clock, missing=tick_before[0], worst_gap=tick_before[1])
                else:
                    if tc < lc:
                        lo[c] = tc
                    if tc > hc:   # (both at the first sample)
                        hi[c] = tc
        for role, sname in wanted:
            samples[role][0].append(t)
            samples[role][1].append(float(dec[sname]))
    gaps.finish()
    rejected += rr.rejected  # messages on the topic that are no CAN frame at all
    if frames == 0 and not rr.truncated:
        raise AnalysisError(f"{path}: no CAN frames on {topic}"
                            + (f" ({rr.rejected_text(topic)})" if rr.rejected else ""))
    used = "sim" if clock.seen and time_source != "log" else "log"
    col = 1 if used == "sim" else 0
    cut_used = cut[col]
    if cut_used is not None:
        why, keep = cut_used
        if col == 1 and frozen is not None:
            clock = frozen
        for role, (ts, vs) in samples.items():
            del ts[keep[role]:], vs[keep[role]:]
        if warn is not None:
            warn(f"{path}: {why}: analysing the part before it")
    missing = [f"{signals[r][0]}.{signals[r][1]}" for r, (ts, _) in samples.items() if not ts]
    if missing:
        raise AnalysisError(f"{path}: missing signals {', '.join(missing)} "
                            f"(needed: {', '.join(f'{m}.{s}' for m, s in signals.values())})")
    if time_source == "sim" and not clock.seen:
        raise AnalysisError(f"{path}: --time sim, but the log has no lock-step ticks (SIM_Sync)")
    if rr.truncated and warn is not None:
        warn(f"{path}: truncated log ({rr.where}); analysing the part before it ends")
    if rr.rejected and warn is not None:
        warn(f"{path}: {rr.rejected_text(topic)}")
    if used == "sim" and clock.missing and warn is not None:
        warn(f"{path}: {clock.missing} lock-step ticks missing from the log (the longest gap {clock.worst_gap[0] * TD:.2f} s "
             f"at {clock.worst_gap[1] * TD:.2f} s): signals held across them")
    series = {r: (np.asarray(ts)[:, col], np.asarray(vs)) for r, (ts, vs) in samples.items()}
    t0 = min(ts[0] for ts, _ in series.values())
    t1 = max(ts[-1] for ts, _ in series.values())
    n = int(round((t1 - t0) / TD)) + 1   # at most MAX_RUN_S / TD + 1: the span was checked sample by sample
    if n < 2:
        raise AnalysisError(f"{path}: the signals span no time ({used} time does not advance)")
    grid = t0 + np.arange(n) * TD

    def held(role: str) -> np.ndarray:
        ts, vs = series[role]
        i = np.searchsorted(ts, grid + 1e-9, side="right") - 1
        return vs[np.clip(i, 0, len(vs) - 1)]

    unit = _unit(codec, signals["speed"])
    v = np.maximum(held("speed") * unit, 0.0)
    p = held("voltage") * held("current")
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * TD)])
    ut, uv = series["u_f"]
    meta = read_metadata(path)
    lack = completeness(path, gaps, clock, meta)
    return RunLog(path, label or _printable(meta.get("strategy", "")) or path.stem, course_slug(meta.get("course", "")),
                  grid - t0, v, p, x,
                  switch_times(ut, uv) - t0, used, rr.where if rr.truncated else None, rejected,
                  clock.missing if used == "sim" else 0, lack.line(), lack.incomplete)


def _time_jump(clock: int, t: float, lo: float, hi: float) -> str:
    """Why a sample at ``t`` cannot join the accepted span [lo, hi] of its clock (0 log, 1 sim), or ''."""
    if lo > hi:
        return ""  # the first sample
    if max(hi, t) - min(lo, t) > MAX_RUN_S:
        return (f"the {'log' if clock == 0 else 'simulation'} time reaches {t:.0f} s, beyond a run's "
                f"{MAX_RUN_S:.0f} s from {lo:.0f} s (a jump, or a corrupted value)")
    if clock == 0 and t - hi > MAX_GAP_S:
        return f"the log time jumps {t - hi:.0f} s at {hi:.2f} s (more than {MAX_GAP_S:.0f} s without a signal)"
    return ""


MAX_NAME_CHARS = 64  # a course or strategy name from a log's metadata (the shipped ones: 7 characters)


def course_slug(name: str) -> str:
    """A course name from a log's metadata as a safe file-name stem (output files are named after it):
    letters, digits, '.', '_' and '-' only, no leading dot, at most MAX_NAME_CHARS; '' stays ''.
    The shipped names ("course1", "short") are unchanged; a name of dots only becomes "course"."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[:MAX_NAME_CHARS].lstrip(".")
    return slug or ("course" if name else "")


def _printable(text: str) -> str:
    """A metadata string fit for one line of output: control characters dropped, at most MAX_NAME_CHARS."""
    return "".join(c for c in text if c.isprintable())[:MAX_NAME_CHARS]


def _unit(codec, ref: tuple[str, str]) -> float:
    sig = next((s for s in codec[ref[0]].signals if s.name == ref[1]), None)
    unit = (getattr(sig, "unit", None) or "km/h").strip()
    return SPEED_SCALE.get(unit, 1 / 3.6)


# -- time -> distance ----------------------------------------------------------------
@dataclass
class DistanceRun:
    run: RunLog
    s: np.ndarray          # m, the D_d grid up to the common length
    t_at: np.ndarray       # s, when each s was reached
    v_at: np.ndarray       # m/s, the speed there
    e_at: np.ndarray       # J drawn up to there
    pre_j: float           # J drawn before the car first moved
    tail_j: float          # J drawn after the last grid point (the rest of the log)
    tail_s: float          # s of motion after the last grid point
    x_end: float           # m, the run's own distance


def time_to_distance(run: RunLog, s: np.ndarray) -> DistanceRun:
    """The run at each distance of ``s`` (which must not pass the run's end)."""
    x, t = run.x, run.t
    inc = np.nonzero(np.diff(x) > 0)[0]
    if inc.size == 0:
        raise AnalysisError(f"{run.path}: the vehicle never moved")
    # The last sample before each rise, and the end of the last rise: strictly increasing.
    xs = np.append(x[inc], x[inc[-1] + 1])
    ts = np.append(t[inc], t[inc[-1] + 1])
    t_at = np.interp(s, xs, ts)
    e = run.e_cum
    te = np.arange(len(e)) * TD
    e_at = np.interp(t_at, te, e)
    v_at = np.interp(t_at, t, run.v)
    e_start = e_at[0]
    return DistanceRun(run, s, t_at, v_at, e_at, float(e_start), float(e[-1] - e_at[-1]),
                       float(ts[-1] - t_at[-1]), float(x[-1]))


# -- corridor, exclusion, substitution ---------------------------------------------------
@dataclass
class RunResultRow:
    path: str
    label: str
    energy_kwh: float            # after substitution
    energy_raw_kwh: float        # as driven (= time-domain energy)
    duration_s: float            # after substitution, from setting off to the last motion
    duration_raw_s: float
    switches: int
    switches_per_s: float
    min_dt_s: float | None
    excluded_m: float            # length of the excluded intervals
    excluded_points: int
    truncated: str | None
    time_source: str
    rejected_frames: int
    missing_ticks: int


@dataclass
class CourseAnalysis:
    course: str
    step_m: float
    s: np.ndarray
    mean: np.ndarray             # m/s
    sigma: np.ndarray
    runs: list[DistanceRun]
    outside: np.ndarray          # bool (runs x points)
    excluded: np.ndarray         # bool (runs x intervals)
    de: np.ndarray               # J per interval after substitution (runs x intervals)
    dt: np.ndarray               # s per interval after substitution
    rows: list[RunResultRow]
    notes: list[str] = field(default_factory=list)

    def labels(self) -> list[str]:
        return list(dict.fromkeys(r.run.label for r in self.runs))

    def table(self, reference: str = "BM5") -> list[dict]:
        """Tables 5.1/5.2: per strategy, the mean over its runs."""
        out = []
        ref = [r.energy_kwh for r in self.rows if r.label == reference]
        e_ref = float(np.mean(ref)) if ref else None
        for lab in self.labels():
            rs = [r for r in self.rows if r.label == lab]
            e = float(np.mean([r.energy_kwh for r in rs]))
            mins = [r.min_dt_s for r in rs if r.min_dt_s is not None]
            out.append({
                "strategy": lab, "runs": len(rs), "energy_kwh": e,
                "energy_raw_kwh": float(np.mean([r.energy_raw_kwh for r in rs])),
                "energy_std_kwh": float(np.std([r.energy_kwh for r in rs], ddof=1)) if len(rs) > 1 else 0.0,
                "imp_vs_ref_pct": None if e_ref is None or lab == reference else (e_ref - e) / e_ref * 100.0,
                "switches": float(np.mean([r.switches for r in rs])),
                "duration_s": float(np.mean([r.duration_s for r in rs])),
                "switches_per_s": float(np.mean([r.switches_per_s for r in rs])),
                "min_dt_s": min(mins) if mins else None,
                "excluded_m": float(np.mean([r.excluded_m for r in rs])),
            })
        return out


def analyse(runs: list[RunLog], step_m: float = DD, n_sigma: float = 2.0, sigma_floor_ms: float = 0.0,
            warn=None) -> CourseAnalysis:
    """§5.1-5.2 over the runs of one course."""
    if not runs:
        raise AnalysisError("no runs to analyse")
    if not (0.01 <= step_m <= 100.0):
        raise AnalysisError(f"--step must lie in [0.01, 100] m, got {step_m:g}")
    notes = []
    ends = np.array([r.x[-1] for r in runs])
    if not np.all(np.isfinite(ends)):
        bad = runs[int(np.nonzero(~np.isfinite(ends))[0][0])]
        raise AnalysisError(f"{bad.path}: its distance is not a number (the speed signal is not available in places)")
    length = float(ends.min())
    if length / step_m + 1 > MAX_DISTANCE_POINTS:
        raise AnalysisError(f"{runs[int(ends.argmin())].path}: {length:.0f} m at D_d = {step_m:g} m is more than "
                            f"{MAX_DISTANCE_POINTS} points (a longer --step, or a log whose speed is wrong)")
    if length < step_m:
        raise AnalysisError(f"{runs[int(ends.argmin())].path}: the vehicle moved only {length:.1f} m")
    short = [r for r in runs if r.x[-1] < 0.95 * ends.max()]
    for r in short:
        notes.append(f"{r.path.name} ends after {r.x[-1]:.0f} m of {ends.max():.0f} m: the comparison covers "
                     f"the first {length:.0f} m")
        if warn:
            warn(notes[-1])
    s = np.arange(0.0, length + 1e-9, step_m)
    druns = [time_to_distance(r, s) for r in runs]
    V = np.array([d.v_at for d in druns])
    mean = V.mean(axis=0)
    if len(runs) >= 2:
        sigma = np.maximum(V.std(axis=0, ddof=1), sigma_floor_ms)
        outside = np.abs(V - mean) > n_sigma * sigma
    else:
        sigma = np.zeros_like(mean)
        outside = np.zeros_like(V, dtype=bool)
        notes.append("one run: no corridor, nothing excluded")
    excluded = outside[:, :-1] | outside[:, 1:]
    de_raw = np.array([np.diff(d.e_at) for d in druns])
    dt_raw = np.array([np.diff(d.t_at) for d in druns])
    de, dt = de_raw.copy(), dt_raw.copy()
    labels = np.array([r.label for r in runs])
    for lab in dict.fromkeys(labels):
        idx = np.nonzero(labels == lab)[0]
        ok = ~excluded[idx]
        n_ok = ok.sum(axis=0)
        for raw, out in ((de_raw, de), (dt_raw, dt)):
            sub = raw[idx]
            mean_ok = np.where(n_ok > 0, (sub * ok).sum(axis=0) / np.maximum(n_ok, 1), sub.mean(axis=0))
            out[idx] = np.where(excluded[idx], mean_ok, sub)
        none_in = int(((n_ok == 0) & excluded[idx].any(axis=0)).sum())
        if none_in:
            notes.append(f"{lab}: {none_in * step_m:.0f} m where every run left the corridor: the mean of all its runs used")
    rows = []
    for i, d in enumerate(druns):
        r = d.run
        dur_raw = float(d.t_at[-1] - d.t_at[0] + d.tail_s)
        n_sw = int(r.switch_t.size)
        rows.append(RunResultRow(
            str(r.path), r.label,
            (d.pre_j + de[i].sum() + d.tail_j) / J_PER_KWH, (d.pre_j + de_raw[i].sum() + d.tail_j) / J_PER_KWH,
            float(dt[i].sum() + d.tail_s), dur_raw, n_sw, n_sw / dur_raw if dur_raw > 0 else 0.0,
            round(float(np.min(np.diff(r.switch_t))), 6) if n_sw >= 2 else None,
            float(excluded[i].sum() * step_m), int(outside[i].sum()), r.truncated, r.time_source, r.rejected_frames,
            r.missing_ticks))
    course = next((r.course for r in runs if r.course), "course")
    return CourseAnalysis(course, step_m, s, mean, sigma, druns, outside, excluded, de, dt, rows, notes)


def group_by_course(runs: list[RunLog]) -> dict[str, list[RunLog]]:
    groups: dict[str, list[RunLog]] = defaultdict(list)
    for r in runs:
        groups[r.course or "course"].append(r)
    return dict(groups)


def stderr_warn(msg: str) -> None:
    print(f"opener analyze: warning: {msg}", file=sys.stderr, flush=True)


__all__ = [
    "SIGNALS",
    "AnalysisError",
    "LogError",
    "analyse",
    "course_slug",
    "group_by_course",
    "read_run",
    "time_to_distance",
]
