#!/usr/bin/env python3
"""The switch predictor's inference in the ECU: time per δ_p call (target <= 50 µs).

    python scripts/bench_predictor.py [--horizon 4] [--calls 20000] [--repeats 7]

Times ``Network.delta_p`` (what the ECU calls at a requested mode change:
min-max normalisation, 7-20-1 sigmoid network, numpy) on the shipped
calibration's network, over feature vectors drawn from the training data's
bounds. Prints the median over the repeats of the mean time per call, with
p99 of single calls, and, measured in the same run for scale, the mean time
of one whole suboptimal-design ECU step without any prediction.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from dbc.common.cli import OneLineParser
from firmware_py.core.calibration import CalibrationError, load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import Inputs

TARGET_US = 50.0


def main() -> int:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=4.0)
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--predictor", default=None, help="weights file (default: the shipped one)")
    a = ap.parse_args()
    try:
        cal = load_calibration(predictor_path=a.predictor)
        if cal.predictors is None:
            raise CalibrationError("no predictor.npz: run opener train-predictor")
        net = cal.predictors.network(a.horizon)
    except CalibrationError as exc:
        ap.exit(2, f"bench_predictor: error: {exc}\n")
    rng = np.random.default_rng(0)
    xs = [tuple(rng.uniform(net.x_min, net.x_max)) for _ in range(a.calls)]
    f = net.delta_p
    means, singles = [], []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        for x in xs:
            f(x)
        means.append((time.perf_counter() - t0) / a.calls * 1e6)
        for x in xs[:2000]:
            s = time.perf_counter_ns()
            f(x)
            singles.append(time.perf_counter_ns() - s)
    em = EnergyManager(cal, "BM2")
    inp = Inputs(accel_pedal_pct=30.0, rear_speed_rpm=3000.0, front_speed_rpm=3000.0, battery_voltage_v=360.0,
                 clutch_state=3)
    steps = []
    for r in range(a.repeats):
        t0 = time.perf_counter()
        for k in range(5000):
            em.step(inp, (r * 5000 + k) * 0.01)
        steps.append((time.perf_counter() - t0) / 5000 * 1e6)
    med = statistics.median(means)
    p99 = float(np.percentile(singles, 99)) / 1000.0
    step = statistics.median(steps)
    print(f"predictor N = {a.horizon:g} s ({net.w1.shape[1]}-{net.w1.shape[0]}-1): δ_p median {med:.2f} µs/call "
          f"(repeats {', '.join(f'{m:.2f}' for m in means)}), p99 single call {p99:.2f} µs")
    print(f"one BM2 ECU step, same run: median {step:.2f} µs; a prediction costs {med / step:.2f} of a step")
    print(f"target <= {TARGET_US:g} µs per call: {'met' if med <= TARGET_US else 'NOT met'}")
    return 0 if med <= TARGET_US else 1


if __name__ == "__main__":
    raise SystemExit(main())
