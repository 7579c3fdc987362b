"""Tables 5.1/5.2 and fig. 5.2-5.5 of a distance-based analysis (``track_analysis``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from vehicle_sim.bench.offline import plotstyle as ps
from vehicle_sim.bench.studies.track_analysis import AnalysisError, CourseAnalysis, course_slug

THESIS = {  # tables 5.1 and 5.2: (energy kWh, imp vs BM5 %, switches, duration s, switches/s, min ΔT s)
    "course1": {"BM2": (0.4182, 3.6, 31, 85.3, 0.36, 0.01), "BM5": (0.4339, None, 0, 81.9, 0.0, None),
                "BM13": (0.4131, 4.8, 9, 89.7, 0.1, 3.5)},
    "course2": {"BM2": (0.6705, 2.9, 87, 204.1, 0.43, 0.01), "BM5": (0.6906, None, 0, 205.2, 0.0, None),
                "BM13": (0.6400, 7.32, 26, 217.9, 0.12, 2.13)},
}
ROWS = (("Energy (kWh)", "energy_kwh", "{:.4f}"), ("Energy imp,BM5 (%)", "imp_vs_ref_pct", "{:.1f}"),
        ("# switches", "switches", "{:.0f}"), ("Duration (s)", "duration_s", "{:.1f}"),
        ("# switches/s", "switches_per_s", "{:.2f}"), ("min ΔT (s)", "min_dt_s", "{:.2f}"))


def _fmt(v, spec: str) -> str:
    return "-" if v is None else spec.format(v)


def table_markdown(a: CourseAnalysis, reference: str = "BM5") -> str:
    rows = a.table(reference)
    head = "| | " + " | ".join(r["strategy"] for r in rows) + " |\n|---|" + "---:|" * len(rows) + "\n"
    body = "".join("| " + name + " | " + " | ".join(_fmt(r[key], spec) for r in rows) + " |\n"
                   for name, key, spec in ROWS)
    return head + body


def thesis_markdown(course: str) -> str | None:
    t = THESIS.get(course)
    if t is None:
        return None
    labs = list(t)
    head = "| thesis | " + " | ".join(labs) + " |\n|---|" + "---:|" * len(labs) + "\n"
    body = "".join("| " + name + " | " + " | ".join(_fmt(t[lab][i], spec) for lab in labs) + " |\n"
                   for i, (name, _, spec) in enumerate(ROWS))
    return head + body


def output_path(out: Path, course: str, suffix: str) -> Path:
    """``out/<course><suffix>``, the course name made a safe slug (it comes from a log's metadata) and the
    result checked to lie inside ``out``: nothing read from a file chooses where a file is written."""
    p = out / f"{course_slug(course) or 'course'}{suffix}"
    if p.resolve().parent != out.resolve():
        raise AnalysisError(f"{p}: would be written outside {out}")  # unreachable with a slug; kept as a guard
    return p


def write_outputs(a: CourseAnalysis, out: Path, reference: str = "BM5", plots: bool = True) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = []
    tab = a.table(reference)
    p = output_path(out, a.course, "_table.md")
    text = f"## {a.course}: mean over runs, after the ±2σ exclusion (D_d = {a.step_m:g} m)\n\n" + table_markdown(a, reference)
    th = thesis_markdown(a.course)
    if th:
        text += f"\nThe thesis (table {'5.1' if a.course == 'course1' else '5.2'}):\n\n" + th
    if a.notes:
        text += "\n" + "".join(f"- {n}\n" for n in a.notes)
    p.write_text(text, encoding="utf-8")
    files.append(p)
    p = output_path(out, a.course, "_runs.csv")
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        fields = list(a.rows[0].__dataclass_fields__)
        w.writerow(fields)
        for r in a.rows:
            w.writerow([getattr(r, f) for f in fields])
    files.append(p)
    p = output_path(out, a.course, "_summary.json")
    p.write_text(json.dumps({"course": a.course, "step_m": a.step_m, "length_m": float(a.s[-1]),
                             "table": tab, "runs": [{k: (float(v) if isinstance(v, np.floating) else v)
                                                     for k, v in r.__dict__.items()} for r in a.rows],
                             "notes": a.notes}, indent=1), encoding="utf-8")
    files.append(p)
    if plots:
        files += plot_all(a, out)
    return files


def _subject(a: CourseAnalysis) -> str:
    """What the figures are of: the course, or - logs without one (a cycle run) - the log."""
    if any(d.run.course for d in a.runs):
        return a.course
    names = sorted({d.run.path.name for d in a.runs})
    return names[0] if len(names) == 1 else f"{len(names)} logs without a course"


def plot_all(a: CourseAnalysis, out: Path) -> list[Path]:
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ps.apply(matplotlib)
    labels = a.labels()
    subject = _subject(a)
    kmh = 3.6
    files = []
    # fig. 5.2: speed over distance, corridor, excluded points
    fig, ax = plt.subplots(figsize=(11, 4.2))
    if len(a.runs) > 1:
        ax.fill_between(a.s, (a.mean - 2 * a.sigma) * kmh, (a.mean + 2 * a.sigma) * kmh, color=ps.BAND,
                        label="mean ± 2σ")
    seen: set[str] = set()
    for i, d in enumerate(a.runs):
        lab = d.run.label
        ax.plot(a.s, d.v_at * kmh, color=ps.strategy_colour(lab), alpha=0.9, **ps.overlap_style(labels.index(lab)),
                label=None if lab in seen else lab)
        seen.add(lab)
        o = a.outside[i]
        if o.any():
            ax.plot(a.s[o][::4], d.v_at[o][::4] * kmh, "x", ms=4, color=ps.REFERENCE)
    ax.plot(a.s, a.mean * kmh, color=ps.REFERENCE, lw=1.2, label="mean")
    if a.outside.any():
        ax.plot([], [], "x", color=ps.REFERENCE, label="excluded")
    ax.set(xlabel=ps.label("distance", "m"), ylabel=ps.label("speed", "km/h"),
           title=f"{subject}: speed over distance, {len(a.runs)} run{'s' * (len(a.runs) > 1)} (fig. 5.2)")
    ps.legend_outside(ax)
    ax.grid(alpha=0.3)
    files.append(ps.save(fig, output_path(out, a.course, "_fig5_2_speed_corridor.png")))
    # fig. 5.3: the run with most exclusions, in time
    i = int(np.argmax(a.outside.sum(axis=1)))
    d = a.runs[i]
    fig, ax = plt.subplots(figsize=(11, 3.6))
    ax.plot(d.run.t, d.run.v * kmh, color=ps.strategy_colour(d.run.label), lw=0.9,
            label=f"{d.run.label}, {d.run.path.name}")
    o = a.outside[i]
    if o.any():
        ax.plot(d.t_at[o], d.v_at[o] * kmh, ".", ms=2, color=ps.REFERENCE, label="excluded")
        title = f"{subject}: the run with the most excluded distance, {a.rows[i].excluded_m:.0f} m (fig. 5.3)"
    else:
        why = "one run, no corridor" if len(a.runs) < 2 else "no run left the ±2σ corridor"
        title = f"{subject}: speed over time; {why}, nothing excluded (fig. 5.3)"
    ax.set(xlabel=ps.label("time", "s"), ylabel=ps.label("speed", "km/h"), title=title)
    ps.legend_outside(ax)
    ax.grid(alpha=0.3)
    files.append(ps.save(fig, output_path(out, a.course, "_fig5_3_excluded_run.png")))
    # fig. 5.4 and 5.5: per strategy, mean over runs (after substitution)
    fig4, ax4 = plt.subplots(figsize=(7, 4.2))
    fig5, ax5 = plt.subplots(figsize=(11, 4.2))
    for j, lab in enumerate(labels):
        idx = [k for k, r in enumerate(a.runs) if r.run.label == lab]
        t_cum = np.concatenate([[0.0], np.cumsum(a.dt[idx].mean(axis=0))])
        e_cum = np.concatenate([[0.0], np.cumsum(a.de[idx].mean(axis=0))]) / 3.6e6
        e_cum += np.mean([a.runs[k].pre_j for k in idx]) / 3.6e6
        ax4.plot(t_cum, a.s, color=ps.strategy_colour(lab), **ps.overlap_style(j), label=lab)
        ax5.plot(a.s, e_cum, color=ps.strategy_colour(lab), **ps.overlap_style(j), label=lab)
    ax4.set(xlabel=ps.label("time", "s"), ylabel=ps.label("distance", "m"),
            title=f"{subject}: distance over time, mean per strategy (fig. 5.4)")
    ax5.set(xlabel=ps.label("distance", "m"), ylabel=ps.label("energy from the battery", "kWh"),
            title=f"{subject}: energy over distance, mean per strategy (fig. 5.5)")
    for ax in (ax4, ax5):
        ps.legend_outside(ax)
        ax.grid(alpha=0.3)
    files.append(ps.save(fig4, output_path(out, a.course, "_fig5_4_distance_time.png")))
    files.append(ps.save(fig5, output_path(out, a.course, "_fig5_5_energy_distance.png")))
    return files


def format_summary(a: CourseAnalysis, reference: str = "BM5") -> str:
    n = len(a.runs)
    lines = [f"{a.course}: {n} run{'s' * (n > 1)}, {a.s[-1]:.0f} m at D_d = {a.step_m:g} m"]
    for r in a.rows:
        lines.append(f"  {Path(r.path).name}: {r.label}, {r.energy_kwh:.4f} kWh (as driven {r.energy_raw_kwh:.4f}), "
                     f"{r.duration_s:.1f} s, {r.switches} switches, excluded {r.excluded_m:.0f} m"
                     + (f", TRUNCATED ({r.truncated})" if r.truncated else ""))
    lines.append("")
    lines.append(table_markdown(a, reference).rstrip())
    lines += [f"  note: {n}" for n in a.notes]
    return "\n".join(lines)
