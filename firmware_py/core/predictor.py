"""The switch predictor of thesis §3.3: δ_p from a small feed-forward network, in plain numpy.

When the suboptimal design asks for a mode change at t = i+1, the network
estimates δ_p (eq. 3.11): near 1, the driver will stay in the new mode over
the next N seconds (switch); near 0, he will be back within N (do not).

Inputs (fig. 3.16), in this order: the accelerator pedal, the torque demand
and the motor speed at i+1, the road inclination, and the pedal, torque and
speed differences to i. Each is min-max normalised per channel with the
training set's bounds (eq. 3.23); one hidden layer of sigmoid units and a
sigmoid output.

The weights come from ``predictor.npz`` (``opener train-predictor``); this
module only evaluates them, so the ECU never imports a training library.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from dbc.common.tomlfile import brief
from firmware_py.core.calfile import CalibrationError, numeric, read_meta, read_npz

FEATURES = ("accel_pedal_pct", "torque_demand_nm", "speed_rpm", "road_grade_pct",
            "d_accel_pedal_pct", "d_torque_demand_nm", "d_speed_rpm")
N_FEATURES = len(FEATURES)
FORMAT = "opener-predictor/1"
DEFAULT_PATH = Path(__file__).resolve().parent.parent / "cal" / "predictor.npz"
ALL_CYCLES = ""   # the held-out cycle of the network trained on every cycle
# Caps on what a predictor file may declare (read_npz caps the bytes): the shipped file
# has 15 networks (3 horizons x 5 held-out choices) of 20 hidden units, horizons 2-6 s.
MAX_NETWORKS = 256
MAX_HIDDEN = 1024
MAX_HORIZON_S = 60.0
MAX_NAME_CHARS = 64      # a network's key and held-out cycle name


def features(pedal: float, torque: float, speed: float, grade: float,
             prev_pedal: float, prev_torque: float, prev_speed: float) -> tuple[float, ...]:
    """The network's inputs at a requested change (i+1), with the differences to the step before (i)."""
    return (pedal, torque, speed, grade, pedal - prev_pedal, torque - prev_torque, speed - prev_speed)


def normalise(x: np.ndarray, x_min: np.ndarray, x_max: np.ndarray) -> np.ndarray:
    """Eq. 3.23, per channel; a channel constant in training maps to 0."""
    span = np.where(x_max > x_min, x_max - x_min, 1.0)
    xn: np.ndarray = (x - x_min) / span  # numpy's stubs type arithmetic on dtype-Any arrays as Any
    return xn


def _sigmoid(z: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return 1.0 / (1.0 + np.exp(-z))


@dataclass(frozen=True)
class Network:
    """One trained predictor: horizon N, the cycle left out of its training ('' = none), weights."""

    horizon_s: float
    held_out: str
    w1: np.ndarray        # (hidden, inputs)
    b1: np.ndarray        # (hidden,)
    w2: np.ndarray        # (hidden,)
    b2: float
    x_min: np.ndarray     # (inputs,) normalisation bounds of the training set
    x_max: np.ndarray
    _scale: np.ndarray = field(default=None, compare=False, repr=False)  # type: ignore[arg-type]  # set by __post_init__

    def __post_init__(self) -> None:
        span = np.where(self.x_max > self.x_min, self.x_max - self.x_min, 1.0)
        object.__setattr__(self, "_scale", 1.0 / span)

    def delta_p(self, x: npt.ArrayLike) -> float:
        """δ_p for one feature vector (raw units, FEATURES order)."""
        xn = (np.asarray(x, dtype=float) - self.x_min) * self._scale
        h = _sigmoid(self.w1 @ xn + self.b1)
        return float(1.0 / (1.0 + math.exp(-(float(self.w2 @ h) + self.b2))))

    def delta_p_batch(self, x: np.ndarray) -> np.ndarray:
        xn = (np.asarray(x, dtype=float) - self.x_min) * self._scale
        return _sigmoid(_sigmoid(xn @ self.w1.T + self.b1) @ self.w2 + self.b2)


@dataclass(frozen=True)
class PredictorSet:
    networks: dict[tuple[float, str], Network]
    meta: dict[str, Any]
    source: str = ""

    @property
    def horizons(self) -> list[float]:
        return sorted({h for h, _ in self.networks})

    def network(self, horizon_s: float, held_out: str = ALL_CYCLES) -> Network:
        net = self.networks.get((float(horizon_s), held_out))
        if net is None:
            have = ", ".join(f"{h:g}" for h in self.horizons) or "none"
            what = f"horizon {horizon_s:g} s" + (f" without {held_out}" if held_out else "")
            raise CalibrationError(f"{self.source}: no network for {what} (horizons: {have} s)")
        return net


def _key(h: float, held_out: str) -> str:
    return f"h{h:g}" + (f"__{held_out}" if held_out else "")


def save_predictors(path: str | Path, networks: list[Network], meta: dict[str, Any]) -> None:
    arrays: dict[str, np.ndarray] = {}
    index = []
    for net in networks:
        k = _key(net.horizon_s, net.held_out)
        index.append({"key": k, "horizon_s": net.horizon_s, "held_out": net.held_out})
        for name in ("w1", "b1", "w2", "x_min", "x_max"):
            arrays[f"{k}.{name}"] = np.asarray(getattr(net, name), dtype=float)
        arrays[f"{k}.b2"] = np.array(float(net.b2))
    meta = {"format": FORMAT, "features": list(FEATURES), "networks": index, **meta}
    np.savez_compressed(path, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)  # type: ignore[arg-type]  # numpy's stub: **kwds are arrays


def parse_predictors(arrays: dict[str, np.ndarray], src: str) -> PredictorSet:
    meta = read_meta(arrays, src, FORMAT)
    if meta.get("features") != list(FEATURES):
        raise CalibrationError(f"{src}: meta.features: expected {', '.join(FEATURES)}")
    index = meta.get("networks")
    if not isinstance(index, list) or not index:
        raise CalibrationError(f"{src}: meta.networks: expected a non-empty list")
    if len(index) > MAX_NETWORKS:
        raise CalibrationError(f"{src}: meta.networks: {len(index)} networks, at most {MAX_NETWORKS}")
    nets: dict[tuple[float, str], Network] = {}
    for entry in index:
        if (not isinstance(entry, dict) or not isinstance(entry.get("key"), str)
                or not 0 < len(entry["key"]) <= MAX_NAME_CHARS or not entry["key"].isprintable()):
            raise CalibrationError(f"{src}: meta.networks: malformed entry {brief(entry)}")
        k, h, held = entry["key"], entry.get("horizon_s"), entry.get("held_out", "")
        if (isinstance(h, bool) or not isinstance(h, (int, float)) or not 0 < h <= MAX_HORIZON_S
                or not isinstance(held, str) or len(held) > MAX_NAME_CHARS or not held.isprintable()):
            raise CalibrationError(f"{src}: meta.networks[{k}]: horizon_s must lie in (0, {MAX_HORIZON_S:g}] s, "
                                   f"held_out a cycle name")
        if (float(h), held) in nets:
            raise CalibrationError(f"{src}: meta.networks[{k}]: a second network for horizon {h:g} s"
                                   + (f" without {held}" if held else ""))
        parts = {}
        for name in ("w1", "b1", "w2", "b2", "x_min", "x_max"):
            a = arrays.get(f"{k}.{name}")
            if a is None:
                raise CalibrationError(f"{src}: missing array '{k}.{name}'")
            try:
                numeric(src, f"{k}.{name}", a)
            except CalibrationError:
                raise CalibrationError(f"{src}: {k}.{name}: expected finite numbers") from None
            if not np.all(np.isfinite(a)):
                raise CalibrationError(f"{src}: {k}.{name}: expected finite numbers")
            parts[name] = a.astype(float)
        w1 = parts["w1"]
        hidden = w1.shape[0] if w1.ndim == 2 else -1
        if (w1.ndim != 2 or w1.shape[1] != N_FEATURES or parts["b1"].shape != (hidden,)
                or parts["w2"].shape != (hidden,) or parts["b2"].shape != ()
                or parts["x_min"].shape != (N_FEATURES,) or parts["x_max"].shape != (N_FEATURES,)):
            raise CalibrationError(f"{src}: {k}: array shapes do not form a {N_FEATURES}-input network")
        if not 1 <= hidden <= MAX_HIDDEN:
            raise CalibrationError(f"{src}: {k}: {hidden} hidden units, 1 to {MAX_HIDDEN}")
        if np.any(parts["x_max"] < parts["x_min"]):
            raise CalibrationError(f"{src}: {k}.x_max: below x_min")
        nets[(float(h), held)] = Network(float(h), held, w1, parts["b1"], parts["w2"], float(parts["b2"]),
                                         parts["x_min"], parts["x_max"])
    return PredictorSet(nets, meta, src)


def load_predictors(path: str | Path | None = None) -> PredictorSet:
    path = Path(path) if path is not None else DEFAULT_PATH
    return parse_predictors(read_npz(path, "predictor file", "predictor file"), str(path))
