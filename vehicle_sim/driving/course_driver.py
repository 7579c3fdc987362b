"""A driver that follows a course by position (thesis ch. 5), not a speed trace by time.

At each step it looks up its plan (``courses.speed_plan`` with this run's
variation) at the car's position: the wanted speed here, and a little ahead
(preview_s at the present speed) for the feed-forward; the pedal law is the
cycle driver's (feed-forward + PI, pedal maps, foot jitter). It waits out its
late start with the brake held, and at the end of the course brakes to a stop
and holds; ``done`` says when it has stood there for ``stand_s``.
"""

from __future__ import annotations

from vehicle_sim.driving.courses import DS, CourseRun
from vehicle_sim.driving.driver import Driver, DriverParams
from vehicle_sim.plant.parameters import PlantParams


class CourseDriver(Driver):
    END_M = 3.0        # within this of the end, a standstill is the finish
    stand_s = 1.0      # standing at the finish this long ends the run

    def __init__(self, params: PlantParams, run: CourseRun, dt: float, driver: DriverParams | None = None) -> None:
        self.dp = driver or DriverParams()
        self.dt = dt
        plan = run.plan
        self.run = run
        self.course = run.course
        self.plan = plan
        self.brake_gain = 1.0
        self._vp = plan.v_plan.tolist()
        self._gp = run.course.grade_pct.tolist()
        self.length = run.course.length_m
        self.delay_steps = int(round(plan.start_delay_s / dt))
        limit = run.time_limit_s or 2.5 * run.duration_s + plan.start_delay_s + 60.0
        self.max_steps = int(round(limit / dt))
        self._car(params)
        self._noise = self._pedal_noise(self.max_steps)
        self.v_ref_now = 0.0
        self.grade_now = self._gp[0]
        self._standing = 0
        self.done = False

    def _lookup(self, table: list, x: float) -> float:
        i = x / DS
        n = len(table) - 1
        if i <= 0.0:
            return table[0]
        if i >= n:
            return table[n]
        j = int(i)
        return table[j] + (table[j + 1] - table[j]) * (i - j)

    def step(self, k: int, v: float, x: float = 0.0) -> tuple[float, float]:
        dp = self.dp
        self.grade_now = g = self._lookup(self._gp, x)
        at_end = x >= self.length - self.END_M
        if k < self.delay_steps or (at_end and v < dp.stop_speed_ms):
            self.v_ref_now = 0.0
            self.integral = 0.0
            if at_end:
                self._standing += 1
                self.done = self._standing * self.dt >= self.stand_s
            return 0.0, dp.hold_brake_pct
        v_ref = 0.0 if x >= self.length else self._lookup(self._vp, x)
        v_ahead = self._lookup(self._vp, x + max(v, 1.0) * dp.preview_s)
        self.v_ref_now = v_ref
        return self.pedals(v, v_ref, (v_ahead - v_ref) / dp.preview_s, g, self._noise[k])

    def v_ref_at(self, k: int) -> float:
        return self.v_ref_now

    def grade_at(self, k: int) -> float:
        return self.grade_now
