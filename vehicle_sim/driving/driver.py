"""Speed-tracking driver: feed-forward from a vehicle model plus PI on speed error.

The driver works the pedals, not torques: accelerator 0-100 % and brake
0-100 %, as a test driver on a chassis dynamometer does.

* Feed-forward: the force the cycle needs a little ahead (preview covers the
  torque lag), from the driver's model of the car: m_eq a + road loads.
  That force becomes pedal travel through the pedal map the driver has learnt:
  full accelerator = the sum of both motors' maximum torque at this speed;
  full brake = ``max_brake_decel_ms2``.
* PI on the speed error corrects what the model misses (V_DC sag, gear
  losses, clutch transients); the integrator stops winding up when the pedal
  saturates.
* Standstill with the cycle at rest: the driver holds the brake.
* A foot is never perfectly still: a small seeded jitter (0.5 % pedal travel
  RMS, 0.5 s correlation, the same for every run with the same seed) rides on
  whichever pedal is pressed. It barely moves the speed trace (RMS error
  +0.01 km/h), but it is what makes a torque demand hover across a switching
  threshold, as on a real car and in the thesis's simulations; set
  ``pedal_noise_pct = 0`` for an ideal foot.

Optional seeded variation (``DriverVariation``) makes repeated runs differ as a
human's do: a late start, a slowly wandering speed offset, firmer or softer
braking.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from vehicle_sim.plant.longitudinal import Longitudinal
from vehicle_sim.plant.parameters import PlantParams
from vehicle_sim.plant.pmsm import PMSM, T_REF_C


def ou_filter(w: np.ndarray, a: float) -> list[float]:
    """y[k] = w[k] + a y[k-1], y[-1] = 0: the first-order recursion scipy.signal.lfilter([1], [1, -a], w)
    computes, to the bit (tests/plant/test_driver.py checks it against scipy). Written out because
    importing scipy.signal took 2.7 s of every run's start, far longer than this loop over a whole
    FTP-75; a recursion does not vectorise in numpy. A list: the driver indexes it per step."""
    y = w.tolist()
    prev = 0.0
    for k, x in enumerate(y):
        prev = y[k] = x + a * prev
    return y


@functools.lru_cache(maxsize=5)  # a default study's five cycles: ~8 MB each for an FTP-75
def pedal_noise(n: int, dt: float, tau_s: float, rms_pct: float, seed: int) -> tuple[float, ...]:
    """The foot's seeded jitter over n steps (Ornstein-Uhlenbeck, stationary RMS ``rms_pct``).
    Kept per process: a study's runs of one cycle share the seed, and a worker would otherwise
    draw and filter the same 247 401 numbers for each of its FTP-75 runs."""
    if rms_pct <= 0.0:
        return (0.0,) * n
    a = math.exp(-dt / tau_s)
    w = np.random.default_rng(seed).standard_normal(n) * rms_pct * math.sqrt(1 - a * a)
    return tuple(ou_filter(w, a))


@dataclass(frozen=True)
class DriverParams:
    kp_per_s: float = 1.2          # speed error (m/s) -> acceleration (m/s²)
    ki_per_s2: float = 0.35
    preview_s: float = 0.3         # feed-forward looks this far ahead (covers the torque lag)
    hold_brake_pct: float = 12.0   # brake held at standstill
    stop_speed_ms: float = 0.15    # below this with the cycle at rest: stop and hold
    pedal_noise_pct: float = 0.5   # RMS jitter on the pressed pedal (percent of travel)
    pedal_noise_tau_s: float = 0.5 # its correlation time
    noise_seed: int = 0


def ornstein_uhlenbeck(rng: np.random.Generator, n: int, sigma: float, a: float) -> np.ndarray:
    """n steps of a stationary Ornstein-Uhlenbeck process (std sigma, step correlation a),
    exact discretisation, started from its stationary distribution."""
    noise = rng.standard_normal(n) * sigma * math.sqrt(1 - a * a)
    x = float(rng.standard_normal()) * sigma
    out = np.empty(n)
    for k in range(n):
        x = a * x + noise[k]
        out[k] = x
    return out


@dataclass(frozen=True)
class DriverVariation:
    """Seeded human variation between runs (0 everywhere = the nominal driver)."""

    seed: int = 0
    start_delay_s: float = 0.0          # maximum of a uniform random late start
    speed_offset_sigma: float = 0.0     # std of the relative speed offset (e.g. 0.03 = 3 %)
    speed_offset_tau_s: float = 30.0    # how slowly the offset wanders
    brake_gain_sigma: float = 0.0       # std of a per-run braking firmness factor

    def realise(self, n: int, dt: float) -> tuple[float, np.ndarray, float]:
        """(start delay s, relative speed offset per step, brake gain) for one run."""
        rng = np.random.default_rng(self.seed)
        delay = float(rng.uniform(0.0, self.start_delay_s)) if self.start_delay_s > 0 else 0.0
        offset = np.zeros(n)
        if self.speed_offset_sigma > 0:
            offset = ornstein_uhlenbeck(rng, n, self.speed_offset_sigma, math.exp(-dt / self.speed_offset_tau_s))
        gain = float(np.exp(rng.normal(0.0, self.brake_gain_sigma))) if self.brake_gain_sigma > 0 else 1.0
        return delay, offset, gain


class Driver:
    """Drives a resampled cycle: call ``step(k, v)`` once per plant step."""

    done = False  # a cycle ends with its trace (a course driver ends itself)

    def __init__(
        self,
        params: PlantParams,
        v_ref: np.ndarray,
        grade_pct: np.ndarray,
        dt: float,
        driver: DriverParams | None = None,
        variation: DriverVariation | None = None,
    ) -> None:
        self.dp = driver or DriverParams()
        self.dt = dt
        n = len(v_ref)
        if variation is not None:
            delay, offset, self.brake_gain = variation.realise(n, dt)
            shift = int(round(delay / dt))
            v = np.concatenate([np.zeros(shift), v_ref])[:n] if shift else v_ref.copy()
            v = v * (1.0 + offset)
            self.v_target = np.maximum(v, 0.0)
        else:
            self.v_target = np.asarray(v_ref, dtype=float)
            self.brake_gain = 1.0
        self.grade = np.asarray(grade_pct, dtype=float)
        lead = max(1, int(round(self.dp.preview_s / dt)))
        ahead = np.concatenate([self.v_target[lead:], np.full(lead, self.v_target[-1])])
        self.a_ff = (ahead - self.v_target) / (lead * dt)
        self.v_ahead = ahead
        # Python lists: per-step indexing of a list is several times cheaper than of an array.
        self._v = self.v_target.tolist()
        self._a = self.a_ff.tolist()
        self._ahead = ahead.tolist()
        self._g = self.grade.tolist()
        self._car(params)
        self._noise = self._pedal_noise(n)

    def _car(self, params: PlantParams) -> None:
        """The driver's model of the car, and a PI that starts at rest."""
        self.lon = Longitudinal(params.vehicle, params.driveline, params.pmsm)
        self.motor = PMSM(params.pmsm)
        self.v_nom = params.pmsm.nominal_dc_voltage_v
        self.m_eq = self.lon.equivalent_mass(True)
        self.brake_force_full = params.vehicle.mass_kg * params.esp_hev.max_brake_decel_ms2
        self.integral = 0.0

    def _pedal_noise(self, n: int) -> tuple[float, ...]:
        dp = self.dp
        draw = pedal_noise if dp.noise_seed is not None else pedal_noise.__wrapped__  # no seed: fresh each run
        return draw(n, self.dt, dp.pedal_noise_tau_s, dp.pedal_noise_pct, dp.noise_seed)

    def step(self, k: int, v: float, x: float = 0.0) -> tuple[float, float]:
        """(accelerator %, brake %) for step k given the measured speed v (m/s)."""
        dp = self.dp
        v_ref = self._v[k]
        if v_ref <= 0.0 and self._ahead[k] <= 0.0 and v < dp.stop_speed_ms:
            self.integral = 0.0
            return 0.0, dp.hold_brake_pct
        return self.pedals(v, v_ref, self._a[k], self._g[k], self._noise[k])

    def pedals(self, v: float, v_ref: float, a_ff: float, grade_pct: float, noise: float) -> tuple[float, float]:
        """The pedal law: feed-forward force for a_ff plus PI on the speed error, as
        pedal travel through the driver's learnt pedal maps, with the foot's jitter."""
        dp, lon = self.dp, self.lon
        err = v_ref - v
        f_roll, f_grade = lon.grade_forces(grade_pct)
        force = self.m_eq * (a_ff + dp.kp_per_s * err + dp.ki_per_s2 * self.integral)
        force += lon.aero(v_ref) + (f_roll if v_ref > 0.0 else 0.0) + f_grade
        if force >= 0.0:
            w = v * lon.ratio / lon.r
            full = lon.wheel_force(2.0 * self.motor.max_torque(w, self.v_nom, T_REF_C))  # the driver knows the car cold
            pedal = 100.0 * force / full if full > 1.0 else 100.0
            saturated = pedal >= 100.0 and err > 0.0
            brake = 0.0
            pedal += noise
            accel = pedal if pedal < 100.0 else 100.0
            if accel < 0.0:
                accel = 0.0
        else:
            pedal = -100.0 * force * self.brake_gain / self.brake_force_full
            saturated = pedal >= 100.0 and err < 0.0
            accel = 0.0
            pedal += noise
            brake = pedal if pedal < 100.0 else 100.0
            if brake < 0.0:
                brake = 0.0
        if not saturated:
            self.integral += err * self.dt
        return accel, brake

    # What the runner records and feeds the plant for step k.
    def v_ref_at(self, k: int) -> float:
        return self._v[k]

    def grade_at(self, k: int) -> float:
        return self._g[k]
