"""`opener train-predictor`: data set, networks and weights of the switch predictor, from scratch.

1. Traces: the ECU's suboptimal design (BM2) drives each cycle once per data
   seed (the driver's pedal jitter differs), with the plant's clutch
   synchronisation on, as in thesis §3.3.3; the ECU's own view is recorded.
2. Samples: every requested mode change, features of fig. 3.16 and the δ_p
   target for each horizon N (predictor_data).
3. Leave one cycle out (table 3.5): for each cycle, a network trained on the
   other cycles only (balanced, normalised with their bounds, early stopping
   on a validation share of them, best of several restarts) is tested on that
   cycle's samples.
4. The ECU's networks: one per horizon trained on every cycle; the held-out
   networks of step 3 are exported too, so a study can test each cycle with
   a network that never saw it.

Writes ``predictor.npz`` (the calibration file), ``dataset.csv``,
``table_3_5.md`` and ``fig3_17_training.png`` to the output folder. The same
seed gives the same weights.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbc.common.errors import EXIT_FAILED, OpenerError
from dbc.common.units import TICK_S
from firmware_py.core.predictor import FEATURES, Network, save_predictors
from vehicle_sim.bench.offline import plotstyle as ps
from vehicle_sim.bench.studies.predictor_data import (
    SOURCE_DESIGN,
    Trace,
    balance,
    change_steps,
    delta_p_targets,
    record_trace,
    samples,
)
from vehicle_sim.bench.studies.predictor_training import Fit, classification_rate, fit_network
from vehicle_sim.loop.report import plural
from vehicle_sim.plant.model import PlantOptions

DEFAULT_CYCLES = ("ftp75", "artemis-urban", "artemis-rural", "artemis-motorway130")  # the thesis's four (no NEDC)
DEFAULT_SEEDS = (0, 1, 2, 3, 4)
DEFAULT_HORIZONS = (2.0, 4.0, 6.0)
THESIS_TABLE_3_5 = {"ftp75": 69, "artemis-urban": 73, "artemis-rural": 75, "artemis-motorway130": 78}


@dataclass
class TrainConfig:
    cycles: list[str] = field(default_factory=lambda: list(DEFAULT_CYCLES))
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    horizons: list[float] = field(default_factory=lambda: list(DEFAULT_HORIZONS))
    hidden: int = 20
    restarts: int = 5
    seed: int = 0
    options: PlantOptions = field(default_factory=lambda: PlantOptions(sync=True, hold_temperatures_c=60.0))
    out: Path = Path("predictor")
    weights: Path | None = None        # default: <out>/predictor.npz
    params_path: str | None = None
    ecu_path: str | None = None
    map_path: str | None = None
    duration_s: float | None = None
    figures: bool = True


@dataclass
class Training:
    config: TrainConfig
    traces: list[Trace]
    networks: list[Network]
    loco: dict[tuple[float, str], dict[str, Any]]       # (h, test cycle) -> rates, sample counts
    fits: dict[tuple[float, str], Fit]
    samples: dict[float, int]
    wall_s: float
    files: list[Path] = field(default_factory=list)


class TrainingError(OpenerError, ValueError):
    """Too little data to train on; one line."""

    code = EXIT_FAILED  # the run could not go on


MIN_PER_CLASS = 10


def _trace_task(args) -> Trace:
    cycle, seed, options, params, ecu, mm, dur = args
    return record_trace(cycle, seed, options, params, ecu, mm, dur)


def _rng(seed: int, horizon_s: float, fold: int) -> np.random.Generator:
    return np.random.default_rng([seed, int(round(horizon_s * 1000)), fold])


def steps(cfg: TrainConfig) -> int:
    """What ``run`` counts through ``on_step``: each trace recorded, each network fitted."""
    return len(cfg.cycles) * len(cfg.seeds) + len(cfg.horizons) * (len(cfg.cycles) + 1)


def run(cfg: TrainConfig, executor, log=lambda s: print(s, file=sys.stderr), on_step=None) -> Training:
    """``on_step(what)``: after each of the ``steps(cfg)`` (a progress bar)."""
    done = on_step or (lambda what: None)
    t0 = time.perf_counter()
    tasks = [(c, s, cfg.options, cfg.params_path, cfg.ecu_path, cfg.map_path, cfg.duration_s)
             for c in cfg.cycles for s in cfg.seeds]
    log(f"opener train-predictor: {plural(len(tasks), SOURCE_DESIGN + ' run')} ({plural(len(cfg.cycles), 'cycle')} x "
        f"{plural(len(cfg.seeds), 'seed')}, sync {'on' if cfg.options.sync else 'off'}) on {executor.describe()}")
    def recorded(it):
        for tr in it:
            done(f"trace {tr.cycle} seed {tr.seed}")
            yield tr
    traces = sorted(recorded(executor.map_unordered(_trace_task, tasks)),
                    key=lambda tr: (cfg.cycles.index(tr.cycle), tr.seed))
    log(f"  traces recorded in {time.perf_counter() - t0:.0f} s")
    networks: list[Network] = []
    loco: dict[tuple[float, str], dict[str, Any]] = {}
    fits: dict[tuple[float, str], Fit] = {}
    n_samples: dict[float, int] = {}
    for h in cfg.horizons:
        per_cycle = {}
        for c in cfg.cycles:
            xs = [samples(tr, h) for tr in traces if tr.cycle == c]
            per_cycle[c] = (np.concatenate([x for x, _ in xs]), np.concatenate([y for _, y in xs]))
        n_samples[h] = sum(len(y) for _, y in per_cycle.values())
        for fold, c in enumerate(cfg.cycles + [""]):
            train_c = [d for d in cfg.cycles if d != c]
            X = np.concatenate([per_cycle[d][0] for d in train_c])
            y = np.concatenate([per_cycle[d][1] for d in train_c])
            small = min(int(np.sum(y >= 0.5)), int(np.sum(y < 0.5)))
            if small < MIN_PER_CLASS:
                raise TrainingError(f"N = {h:g} s: only {small} samples of the smaller class to train on "
                                    f"({', '.join(train_c)}); drive longer or more seeds")
            rng = _rng(cfg.seed, h, fold)
            test: tuple[np.ndarray, np.ndarray] | None = None   # the left-out cycle's, balanced (c: "" has none)
            if c:
                Xt, yt = per_cycle[c]
                test = balance(Xt, yt, _rng(cfg.seed, h, 100 + fold))
            net, fit = fit_network(X, y, h, c, rng, cfg.hidden, cfg.restarts,
                                   monitor=test if test is not None and len(test[1]) else None)
            networks.append(net)
            fits[(h, c)] = fit
            done(f"N = {h:g} s, " + (f"test {c}" if c else "all cycles"))
            if test is not None:
                Xb, yb = test
                loco[(h, c)] = {"rate_balanced": classification_rate(net, Xb, yb),
                                "rate_all": classification_rate(net, Xt, yt),
                                "test_samples": int(len(yt)), "test_share_switch": float(np.mean(yt)),
                                "train_samples": int(len(y)), "epochs": fit.best_iter}
                log(f"  N = {h:g} s, test {c}: {100 * loco[(h, c)]['rate_balanced']:.0f} % correct "
                    f"(balanced, {len(yb)} samples; {fit.best_iter} iterations)")
    return Training(cfg, traces, networks, loco, fits, n_samples, time.perf_counter() - t0)


def write(tr: Training) -> list[Path]:
    cfg = tr.config
    cfg.out.mkdir(parents=True, exist_ok=True)
    weights = cfg.weights or cfg.out / "predictor.npz"
    weights.parent.mkdir(parents=True, exist_ok=True)
    meta = {"created_by": "opener train-predictor", "seed": cfg.seed, "cycles": cfg.cycles,
            "data_seeds": cfg.seeds, "horizons_s": cfg.horizons, "hidden": cfg.hidden, "restarts": cfg.restarts,
            "source_design": SOURCE_DESIGN, "sync": cfg.options.sync,
            "hold_temperatures_c": cfg.options.hold_temperatures_c, "duration_s": cfg.duration_s,
            "samples": {f"{h:g}": n for h, n in tr.samples.items()},
            "leave_one_cycle_out": {f"{h:g}/{c}": v for (h, c), v in tr.loco.items()}}
    save_predictors(weights, tr.networks, meta)
    files = [weights, _write_dataset(tr, cfg.out / "dataset.csv"), _write_table(tr, cfg.out / "table_3_5.md")]
    if cfg.figures:
        files.append(_training_figure(tr, cfg.out / "fig3_17_training.png"))
    (cfg.out / "training.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    files.append(cfg.out / "training.json")
    tr.files = files
    return files


def _write_dataset(tr: Training, path: Path) -> Path:
    """Every sample with its targets per horizon (blank where the horizon runs past the end)."""
    hs = tr.config.horizons
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["cycle", "seed", "step", "t_s", "to_two_motors", *FEATURES, *[f"delta_p_target_{h:g}s" for h in hs]])
        for t in tr.traces:
            steps = change_steps(t.two)
            targets = []
            for h in hs:
                kept, y = delta_p_targets(t.two, steps, int(round(h / TICK_S)))
                targets.append(dict(zip(kept.tolist(), y.tolist())))
            for j in steps.tolist():
                f = (t.pedal[j], t.torque[j], t.speed[j], t.grade[j], t.pedal[j] - t.pedal[j - 1],
                     t.torque[j] - t.torque[j - 1], t.speed[j] - t.speed[j - 1])
                w.writerow([t.cycle, t.seed, j, f"{t.t[j]:.2f}", int(t.two[j]), *[f"{v:.6g}" for v in f],
                            *[("" if j not in d else int(d[j])) for d in targets]])
    return path


def table_3_5(tr: Training) -> str:
    cyc = tr.config.cycles
    lines = ["| Correct prediction (left-out cycle) | " + " | ".join(cyc) + " |", "|---|" + "---|" * len(cyc)]
    for h in tr.config.horizons:
        lines.append(f"| N = {h:g} s, balanced test set | "
                     + " | ".join(f"{100 * tr.loco[(h, c)]['rate_balanced']:.0f} %" for c in cyc) + " |")
        lines.append(f"| N = {h:g} s, every change | "
                     + " | ".join(f"{100 * tr.loco[(h, c)]['rate_all']:.0f} %" for c in cyc) + " |")
    lines.append("| thesis (table 3.5, its N = 4 s) | "
                 + " | ".join(f"{THESIS_TABLE_3_5[c]} %" if c in THESIS_TABLE_3_5 else "-" for c in cyc) + " |")
    return "\n".join(lines)


def _write_table(tr: Training, path: Path) -> Path:
    cfg = tr.config
    h0 = cfg.horizons[0]
    counts = " | ".join(f"{c}: {tr.loco[(h0, c)]['test_samples']} ({100 * tr.loco[(h0, c)]['test_share_switch']:.0f} % δ_p = 1)"
                        for c in cfg.cycles)
    text = (f"# Switch predictor: leave-one-cycle-out classification (table 3.5)\n\n"
            f"Each column: a {len(FEATURES)}-{cfg.hidden}-1 sigmoid network trained on the other cycles' samples "
            f"only, tested on this cycle's. Data: {SOURCE_DESIGN} runs with the clutch synchronisation "
            f"{'on' if cfg.options.sync else 'off'}, driver seeds {', '.join(map(str, cfg.seeds))}; "
            f"best of {cfg.restarts} restarts by validation MSE; seed {cfg.seed}.\n\n"
            f"{table_3_5(tr)}\n\nSamples per cycle at N = {h0:g} s: {counts}.\n"
            f"The balanced rate is the thesis's measure (both classes the same size); 'every change' "
            f"is the rate over all of the cycle's requested changes.\n")
    path.write_text(text, encoding="utf-8")
    return path


def _training_figure(tr: Training, path: Path) -> Path:
    """Fig. 3.17: MSE over the iterations of one training (N = 4 s where trained, the rural cycle left out)."""
    import matplotlib  # deferred: matplotlib (with pyplot ~1.6 s to import) only where a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hs = tr.config.horizons
    h = 4.0 if 4.0 in hs else hs[0]
    c = "artemis-rural" if (h, "artemis-rural") in tr.fits else tr.config.cycles[0]
    fit = tr.fits[(h, c)]
    hist = np.array(fit.history) if fit.history else np.zeros((0, 2))
    ps.apply(matplotlib)
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(hist):
        it = np.arange(1, len(hist) + 1)
        ax.semilogy(it, hist[:, 0], label="training")
        ax.semilogy(it, hist[:, 1], label="validation (early stopping)")
        if hist.shape[1] > 2:
            ax.semilogy(it, hist[:, 2], label=f"test ({c}, never trained on)")
        ax.axvline(fit.best_iter, color=ps.REFERENCE, ls="--", lw=0.8, label=f"early stop ({fit.best_iter})")
    ax.set_xlabel("iteration (conjugate gradient)")
    ax.set_ylabel("MSE (eq. 3.21)")
    ax.set_title(f"Predictor training, N = {h:g} s, {c} left out (best of {tr.config.restarts} restarts)")
    ps.legend_outside(ax, where="below", ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return ps.save(fig, path)
