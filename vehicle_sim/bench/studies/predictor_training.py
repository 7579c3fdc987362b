"""Training the switch predictor (thesis §3.3.2): one hidden layer, sigmoid units, MSE, early stopping.

The thesis trains a 7-20-1 feed-forward network with sigmoid hidden and
output units on the mean squared error (eq. 3.21) by scaled conjugate
gradients (Matlab trainSCG), stops early at the minimum of the validation
error, and keeps the best of several random initialisations. Here the
optimiser is SciPy's conjugate-gradient method (``scipy.optimize.minimize``,
method "CG") on the exact MSE and its back-propagated gradient; scikit-learn's
MLP was not used because it cannot combine a sigmoid output with a squared
error (its regressor's output is linear, its classifier's loss is log-loss),
which is the network the thesis describes. Early stopping is a callback that
tracks the validation MSE each iteration, keeps the best weights and stops
after ``patience`` iterations without improvement.

Only the bench imports this module; the ECU evaluates the exported weights
with ``firmware_py.core.predictor`` (numpy only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from firmware_py.core.predictor import N_FEATURES, Network
from vehicle_sim.bench.studies.predictor_data import balance, minmax, normalise


def _sig(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # = 1/(1+e^-z), without overflow warnings


def unpack(theta: np.ndarray, n_in: int, hidden: int):
    k = hidden * n_in
    w1 = theta[:k].reshape(hidden, n_in)
    b1 = theta[k:k + hidden]
    w2 = theta[k + hidden:k + 2 * hidden]
    return w1, b1, w2, theta[-1]


def forward(theta: np.ndarray, X: np.ndarray, hidden: int) -> np.ndarray:
    w1, b1, w2, b2 = unpack(theta, X.shape[1], hidden)
    return _sig(_sig(X @ w1.T + b1) @ w2 + b2)


def mse_and_grad(theta: np.ndarray, X: np.ndarray, y: np.ndarray, hidden: int) -> tuple[float, np.ndarray]:
    """Eq. 3.21 and its gradient by back-propagation (sigmoid output: δ = 2(ŷ-t)ŷ(1-ŷ)/L)."""
    w1, b1, w2, b2 = unpack(theta, X.shape[1], hidden)
    h = _sig(X @ w1.T + b1)
    out = _sig(h @ w2 + b2)
    err = out - y
    L = len(y)
    d_out = 2.0 * err * out * (1.0 - out) / L
    d_h = np.outer(d_out, w2) * h * (1.0 - h)
    grad = np.concatenate([(d_h.T @ X).ravel(), d_h.sum(axis=0), h.T @ d_out, [d_out.sum()]])
    return float(np.mean(err * err)), grad


def init_theta(rng: np.random.Generator, n_in: int, hidden: int) -> np.ndarray:
    """Uniform in ±1/sqrt(fan-in) per layer (inputs normalised to [0, 1])."""
    w1 = rng.uniform(-1.0, 1.0, (hidden, n_in)) / np.sqrt(n_in)
    b1 = rng.uniform(-1.0, 1.0, hidden) / np.sqrt(n_in)
    w2 = rng.uniform(-1.0, 1.0, hidden) / np.sqrt(hidden)
    return np.concatenate([w1.ravel(), b1, w2, [0.0]])


@dataclass
class Fit:
    theta: np.ndarray
    val_mse: float
    best_iter: int
    history: list[tuple[float, ...]] = field(default_factory=list)   # (train, validation[, test] MSE) per iteration
    restart: int = 0


class _EarlyStop:
    def __init__(self, X, y, Xv, yv, hidden, patience, monitor=None):
        self.X, self.y, self.Xv, self.yv, self.hidden, self.patience = X, y, Xv, yv, hidden, patience
        self.monitor = monitor   # (X, y) watched only (fig. 3.17's test curve), never used to stop
        self.best = np.inf
        self.best_theta = None
        self.best_iter = 0
        self.it = 0
        self.history: list[tuple[float, ...]] = []   # (train, validation[, test] MSE), as Fit.history

    def __call__(self, intermediate_result):
        theta = intermediate_result.x
        self.it += 1
        v = float(np.mean((forward(theta, self.Xv, self.hidden) - self.yv) ** 2))
        row = (float(intermediate_result.fun), v)
        if self.monitor is not None:
            row += (float(np.mean((forward(theta, self.monitor[0], self.hidden) - self.monitor[1]) ** 2)),)
        self.history.append(row)
        if v < self.best - 1e-12:
            self.best, self.best_theta, self.best_iter = v, theta.copy(), self.it
        elif self.it - self.best_iter >= self.patience:
            raise StopIteration


def train_once(X, y, Xv, yv, rng, hidden=20, max_iter=1000, patience=25, monitor=None) -> Fit:
    theta0 = init_theta(rng, X.shape[1], hidden)
    stop = _EarlyStop(X, y, Xv, yv, hidden, patience, monitor)
    minimize(mse_and_grad, theta0, args=(X, y, hidden), jac=True, method="CG",
             options={"maxiter": max_iter, "gtol": 1e-8}, callback=stop)
    theta = stop.best_theta if stop.best_theta is not None else theta0
    return Fit(theta, stop.best, stop.best_iter, stop.history)


def train(X, y, rng, hidden=20, restarts=5, validation=0.2, max_iter=1000, patience=25, monitor=None) -> Fit:
    """Balanced classes, a disjoint validation share for early stopping, the best of ``restarts``."""
    Xb, yb = balance(X, y, rng)
    n_val = max(1, int(round(validation * len(yb))))
    Xv, yv, Xt, yt = Xb[:n_val], yb[:n_val], Xb[n_val:], yb[n_val:]   # balance() shuffled them
    best = None
    for r in range(restarts):
        fit = train_once(Xt, yt, Xv, yv, rng, hidden, max_iter, patience, monitor)
        fit.restart = r
        if best is None or fit.val_mse < best.val_mse:
            best = fit
    if best is None:   # no restart ran: there is no network to return
        raise ValueError(f"restarts must be >= 1 (got {restarts})")
    return best


def fit_network(X_raw: np.ndarray, y: np.ndarray, horizon_s: float, held_out: str, rng: np.random.Generator,
                hidden=20, restarts=5, monitor=None, **kw) -> tuple[Network, Fit]:
    """Normalise with the training set's own bounds (eq. 3.23), train, and package for the ECU.
    ``monitor`` (raw X, y): a test set whose MSE is recorded each iteration, for the plot only."""
    x_min, x_max = minmax(X_raw)
    mon = None if monitor is None else (normalise(monitor[0], x_min, x_max), monitor[1])
    fit = train(normalise(X_raw, x_min, x_max), y, rng, hidden, restarts, monitor=mon, **kw)
    w1, b1, w2, b2 = unpack(fit.theta, N_FEATURES, hidden)
    return Network(horizon_s, held_out, w1.copy(), b1.copy(), w2.copy(), float(b2), x_min, x_max), fit


def classification_rate(net: Network, X: np.ndarray, y: np.ndarray) -> float:
    """Share of correct predictions (δ_p >= 0.5 for a recommended switch)."""
    if len(y) == 0:
        return float("nan")
    return float(np.mean((net.delta_p_batch(X) >= 0.5) == (y >= 0.5)))
