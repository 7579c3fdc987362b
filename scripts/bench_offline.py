#!/usr/bin/env python3
"""Speed of the rig's offline commands, measured in one run, each beside its floor.

    python scripts/bench_offline.py [--repeats 3] [--log NEDC.mcap] [--no-study] [--study-repeats N]

Rows (the offline commands' speed targets, measured on the project's 2-core machine):

1. ``opener simulate --cycle ftp75 --strategy BM13 --no-reference``: wall time of
   the whole command (interpreter start to exit) and its peak RSS (target <= 5 s,
   <= 200 MB), beside the floor the command cannot go under: a fresh interpreter
   importing the modules of ``opener simulate`` and exiting;
2. ``opener replay`` / ``opener analyze`` of a full NEDC log recorded by ``opener
   run`` (targets <= 8 s / <= 5 s), beside reading every message of the same MCAP
   with the mcap library and nothing else (not a floor: the rig's own reader,
   ``bench/logs/mcap_reader.py``, is faster than the library's; ``--log`` reuses a
   log, else one is recorded first, which takes minutes on a slow machine);
3. the default ``opener study`` (20 designs x 5 cycles, local executor, target
   <= 300 s), beside its 100 runs' loop time summed and shared over the cores;
4. the ECU's step time, p99 over a full FTP-75 (``scripts/bench_ecu.py``, BM13;
   it stays <= 20 us), beside the median;
5. (``--formats``) the log formats side by side: the same NEDC drive recorded by
   ``opener run`` in format 1 (/can/raw one message a frame, ``OPENER_LOG_LAYOUT=frame``)
   and format 2 (one message a tick), and for each: its size and message-index bytes
   (all, and /can/raw's) per frame, ``opener replay``, ``opener analyze`` and ``opener
   export`` to each of the six formats, beside ``opener simulate`` of the same cycle and
   strategy (the targets are ratios to it: replay and export <= 1x, analyze <= 0.5x), and
   the recorder's CPU per frame (the same frames fed to McapLog in each layout).

Every figure is the median of ``--repeats`` runs (the study's of
``--study-repeats``: 1 by default, it takes minutes). Run it on a quiet machine;
the ratios to the floors measured in the same run say more than the seconds on a
noisy one.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbc.common.cli import OneLineParser  # noqa: E402


def measured(argv: list[str], timeout: float = 3600) -> tuple[float, float, str]:
    """(wall s, peak RSS MB, stdout) of ``argv`` run under a small wrapper that reports its
    child's own peak RSS (os.wait4), so the figures of earlier rows do not leak in."""
    wrapper = (
        "import os, subprocess, sys, time, json\n"
        "t = time.perf_counter()\n"
        "p = subprocess.Popen(sys.argv[1:], stdout=open(os.environ['BENCH_OUT'], 'w'))\n"
        "_, status, ru = os.wait4(p.pid, 0)\n"
        "print(json.dumps({'wall': time.perf_counter() - t, 'rss_kb': ru.ru_maxrss, 'rc': os.waitstatus_to_exitcode(status),\n"
        "                  'cpu': ru.ru_utime + ru.ru_stime}))\n"
    )
    with tempfile.NamedTemporaryFile("r", suffix=".out") as f:
        p = subprocess.run([sys.executable, "-c", wrapper, *argv], capture_output=True, text=True, cwd=ROOT,
                           timeout=timeout, env={**os.environ, "BENCH_OUT": f.name})
        if p.returncode != 0:
            raise SystemExit(f"bench: wrapper failed: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
        r = json.loads(p.stdout)
        if r["rc"] != 0:
            raise SystemExit(f"bench: {' '.join(argv[2:6])} ... exited {r['rc']}: {p.stderr.strip()[-300:]}")
        LAST_CPU[:] = [r["cpu"]]
        return r["wall"], r["rss_kb"] / 1024.0, Path(f.name).read_text()


LAST_CPU: list[float] = [0.0]   # the CPU seconds (user + system) of the last ``measured`` command


def timed(n: int, argv: list[str]) -> tuple[float, float]:
    """(wall s, CPU s) of ``argv``, medians of n: on a shared machine the CPU time is the steadier figure."""
    walls, cpus = [], []
    for _ in range(n):
        walls.append(measured(argv)[0])
        cpus.append(LAST_CPU[0])
    return statistics.median(walls), statistics.median(cpus)


def opener(*args: str) -> list[str]:
    return [sys.executable, "-m", "vehicle_sim.commands", *args]


def median_of(n: int, argv: list[str]) -> tuple[float, float, list[str]]:
    runs = [measured(argv) for _ in range(n)]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs), [r[2] for r in runs]


def mcap_read_floor(path: Path, n: int) -> float:
    """Seconds to read every message of ``path`` with the mcap library (no decoding), median of n."""
    code = ("import sys\nfrom mcap.reader import make_reader\nk = 0\n"
            "with open(sys.argv[1], 'rb') as f:\n"
            "    for _s, _c, m in make_reader(f).iter_messages():\n        k += len(m.data)\n")
    return median_of(n, [sys.executable, "-c", code, str(path)])[0]


def main() -> int:
    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="runs per row; the median is printed (default 3)")
    ap.add_argument("--log", type=Path, help="a full NEDC log of opener run to replay and analyze (default: record one)")
    ap.add_argument("--no-study", action="store_true", help="skip the default study (minutes)")
    ap.add_argument("--study-repeats", type=int, default=1, help="runs of the default study (default 1)")
    ap.add_argument("--formats", action="store_true", help="row 5: format 1 against format 2 (minutes)")
    ap.add_argument("--duration", type=float, help="row 5: s of NEDC to drive (default all of it, 1180 s)")
    ap.add_argument("--only", choices=("simulate", "logs", "study", "ecu", "formats"), action="append",
                    help="run only these rows (repeatable)")
    a = ap.parse_args()
    if a.repeats < 1 or a.study_repeats < 1:
        ap.error("--repeats and --study-repeats must be >= 1")
    rows = set(a.only or ("simulate", "logs", "study", "ecu", *(("formats",) if a.formats else ())))
    if a.no_study:
        rows.discard("study")
    n = a.repeats
    tmp = Path(tempfile.mkdtemp(prefix="opener-bench-offline-"))
    print(f"offline speed, medians of {n}; python {sys.version.split()[0]}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f} at the start")

    floor, floor_rss, _ = median_of(n, [sys.executable, "-c", "import vehicle_sim.commands.simulate"])
    if "simulate" in rows:
        wall, rss, outs = median_of(n, opener("simulate", "--cycle", "ftp75", "--strategy", "BM13", "--no-reference",
                                              "--no-progress", "--json"))
        loop = statistics.median(json.loads(o)["wall_s"] for o in outs)
        print(f"  1. simulate FTP-75 BM13: {wall:6.2f} s wall, {rss:4.0f} MB peak RSS (targets <= 5 s, <= 200 MB); "
              f"of it the loop {loop:.2f} s = {247401 / loop:.0f} ticks/s; floor (start + imports) {floor:.2f} s, "
              f"{floor_rss:.0f} MB")

    if "logs" in rows:
        log = a.log
        if log is None:
            log = tmp / "nedc.mcap"
            t0 = time.perf_counter()
            measured(opener("run", "--cycle", "nedc", "--embedded", "--no-reference", "--no-progress", "--log", str(log),
                            "--json"))
            print(f"     (recorded a full NEDC log in {time.perf_counter() - t0:.0f} s: {log})")
        if not log.is_file():
            raise SystemExit(f"bench: no such log: {log}")
        raw = mcap_read_floor(log, n)
        size = log.stat().st_size / 1e6
        rep, rep_rss, _ = median_of(n, opener("replay", str(log), "--no-progress"))
        ana, ana_rss, _ = median_of(n, opener("analyze", str(log), "--out", str(tmp / "analysis"), "--no-progress",
                                              "--quiet", "--json"))
        print(f"  2. replay of a full NEDC log ({size:.1f} MB): {rep:6.2f} s wall, {rep_rss:.0f} MB (target <= 8 s); "
              f"analyze {ana:6.2f} s, {ana_rss:.0f} MB (target <= 5 s); reference: the mcap library reads its "
              f"messages in {raw:.2f} s")

    if "study" in rows:
        walls, loops = [], []
        for i in range(a.study_repeats):
            out = tmp / f"study{i}"
            wall, rss, _o = measured(opener("study", "--out", str(out), "--no-progress", "--json"))
            walls.append(wall)
            loops.append(_study_loop_s(out))
        jobs = os.cpu_count() or 1
        print(f"  3. default study (100 runs, local executor): {statistics.median(walls):6.1f} s wall "
              f"(median of {a.study_repeats}; target <= 300 s); its runs' loops {statistics.median(loops):.0f} s "
              f"summed, / {jobs} cores = {statistics.median(loops) / jobs:.0f} s")
    if "ecu" in rows:
        p = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_ecu.py"), "--strategies", "BM13",
                            "--repeats", str(n)], capture_output=True, text=True, cwd=ROOT, timeout=3600)
        line = next((x.split() for x in p.stdout.splitlines() if x.startswith("BM13")), None)
        if p.returncode != 0 or line is None:
            raise SystemExit(f"bench: bench_ecu.py failed: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
        print(f"  4. ECU step over FTP-75, BM13: p99 {float(line[2]):.1f} us (stays <= 20 us), median {float(line[1]):.1f} us, "
              f"max {float(line[3]):.1f} us")
    if "formats" in rows:
        formats_row(tmp, n, a.duration)
    return 0


EXPORTS = (".asc", ".blf", ".log", ".trc", ".csv", ".mf4")


def formats_row(tmp: Path, n: int, duration: float | None) -> None:
    """Row 5: one drive recorded in each format, every reader timed on both, beside simulate."""
    from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_messages

    cut = ["--duration", str(duration)] if duration else []
    sim, sim_cpu = timed(n, opener("simulate", "--cycle", "nedc", "--strategy", "BM13", *cut, "--no-reference",
                                   "--no-progress", "--json"))
    logs = {}
    for fmt, layout in (("format 1", "frame"), ("format 2", "tick")):
        log = tmp / f"nedc_{layout}.mcap"
        os.environ["OPENER_LOG_LAYOUT"] = layout   # (the recorder's, inherited by opener run)
        try:
            _, _, out = measured(opener("run", "--cycle", "nedc", "--strategy", "BM13", *cut, "--embedded",
                                        "--no-reference", "--no-progress", "--log", str(log), "--json"))
        finally:
            del os.environ["OPENER_LOG_LAYOUT"]
        logs[fmt] = (log, json.loads(out))
    print(f"  5. NEDC{f' {duration:.0f} s' if duration else ''} BM13, medians of {n}; simulate {sim:.2f} s wall, "
          f"{sim_cpu:.2f} s CPU (the ratios below: wall to wall, CPU to CPU)")
    for fmt, (log, run) in logs.items():
        rep = ReadReport()
        for _ in iter_messages(log, {"/none"}, rep):
            pass
        frames = rep.topics["/can/raw"] and run["recorded_frames"]
        idx_all, idx_raw = _index_bytes(log)
        size = log.stat().st_size
        t_rep, c_rep = timed(n, opener("replay", str(log), "--no-progress"))
        t_ana, c_ana = timed(n, opener("analyze", str(log), "--out", str(tmp / f"an_{log.stem}"), "--no-progress",
                                       "--quiet", "--json"))
        print(f"     {fmt}: {size / 1e6:.1f} MB, {rep.messages} messages ({rep.topics['/can/raw']} on /can/raw) for "
              f"{frames} frames, {size / frames:.1f} bytes a frame; message indexes {idx_all / frames:.1f} bytes a "
              f"frame, /can/raw's {idx_raw / frames:.2f}; run {run['wall_s']:.1f} s")
        print(f"       replay {t_rep:6.2f} s ({t_rep / sim:4.2f}x), CPU {c_rep:6.2f} s ({c_rep / sim_cpu:4.2f}x)   "
              f"analyze {t_ana:6.2f} s ({t_ana / sim:4.2f}x), CPU {c_ana:6.2f} s ({c_ana / sim_cpu:4.2f}x)")
        cells = []
        for ext in EXPORTS:
            t, c = timed(n, opener("export", str(log), str(tmp / f"x_{log.stem}{ext}"), "--overwrite",
                                   "--no-progress"))
            cells.append(f"{ext} {t:.2f} s ({t / sim:.2f}x; CPU {c:.2f} s, {c / sim_cpu:.2f}x)")
        print("       export " + ", ".join(cells), flush=True)
    f1 = _recorder_cpu(logs["format 1"][0], n)
    print("     recorder CPU a frame (the same frames, McapLog's writer thread and close): " +
          ", ".join(f"{k} {v:.1f} us" for k, v in f1.items()), flush=True)


def _index_bytes(log: Path) -> tuple[int, int]:
    """(all message-index bytes, /can/raw's) of a finished log, from its records: 15 bytes a
    channel's index record and 16 an entry (what bench_log.py's summary-based figure counts)."""
    from mcap.reader import make_reader
    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader

    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
    raw = next(c.id for c in summary.channels.values() if c.topic == "/can/raw")
    total = sum(c.message_index_length for c in summary.chunk_indexes)
    mine = 0
    with open(log, "rb") as fh:
        for rec in StreamReader(fh, skip_magic=False).records:
            if isinstance(rec, MessageIndex) and rec.channel_id == raw:
                mine += 15 + 16 * len(rec.records)
    return total, mine


def _recorder_cpu(log: Path, n: int) -> dict[str, float]:
    """us of CPU a frame for McapLog to record ``log``'s frames (lock-step), in each layout, median of n:
    the frames queued first, then the writer's thread and close timed (the process's CPU time)."""
    code = ("import sys, time, os\n"
            "from vehicle_sim.bench.logs.mcap_reader import iter_frames\n"
            "from vehicle_sim.bench.logs.mcap_writer import McapLog\n"
            "frames = [(t, f, d) for t, f, d, _ in iter_frames(sys.argv[1], publish_time=True)]\n"
            "best = {}\n"
            "for layout in ('frame', 'tick'):\n"
            "    out = sys.argv[2] + layout\n"
            "    log = McapLog(out, tick_time=True, raw_layout=layout, overwrite=True, flush_interval_s=1e9)\n"
            "    log._thread.join(0.05)\n"
            "    c0 = time.process_time()\n"
            "    for t, f, d in frames: log._q.put((0, t, f, d, False, False, False, False))\n"
            "    c1 = time.process_time()\n"
            "    log.close()\n"
            "    best[layout] = (time.process_time() - c1) / len(frames) * 1e6\n"
            "    os.remove(out)\n"
            "print(best['frame'], best['tick'])\n")
    runs = []
    for _ in range(n):
        p = subprocess.run([sys.executable, "-c", code, str(log), str(log.with_suffix(".cpu"))], capture_output=True,
                           text=True, cwd=ROOT, timeout=3600)
        if p.returncode != 0:
            raise SystemExit(f"bench: recorder CPU: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
        runs.append([float(x) for x in p.stdout.split()])
    return {"format 1": statistics.median(r[0] for r in runs), "format 2": statistics.median(r[1] for r in runs)}


def _study_loop_s(out: Path) -> float:
    """The summed loop time (wall_s) of a study's runs, from its results.csv."""
    import csv

    with open(out / "results.csv", newline="") as f:
        return sum(float(r.get("wall_s") or 0.0) for r in csv.DictReader(f))


if __name__ == "__main__":
    sys.exit(main())
