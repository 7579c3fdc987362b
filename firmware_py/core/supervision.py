"""Supervision of the ECU's inputs: E2E, plausibility, timeouts, and what losing an input means.

Every input message has its expected period from the DBC. Per message:

* each frame is checked as a whole - length, CRC, alive counter (dbc.e2e), or
  for an authenticated message its MAC and freshness (dbc.secoc) - and
  rejected as a whole if any check fails; so is a frame with a signal
  'not available' (SNA) or outside its plausible range: the message is not
  refreshed, all its signals keep their last valid values (never a partial
  update);
* ``miss_periods`` (3) periods without a valid frame: the message is
  *missing*, its values are held and the ECU is DEGRADED. Three periods (30 ms
  for 10 ms frames) ride out one or two late or lost frames on a loaded bus
  without reacting, and still react before the next torque request matters;
* ``fail_periods`` (10) periods: the message has *failed* - 100 ms for a 10 ms
  frame is a lost node, not jitter. A message the ECU cannot drive without
  (pedals, motor status, battery status) sends it to SAFE_STOP, where traction
  torque ramps to zero within ``safe_stop_ramp_s`` (100 ms); any other message
  is replaced by a conservative substitute (e.g. no recuperation, reduced
  battery limits) and the ECU stays DEGRADED;
* a message the ECU cannot drive without that has not been received since
  power-up keeps the ECU in INIT: no torque, and no fault either - the other
  node may simply be booting (AUTOSAR E2E's 'no data yet' state). The
  timeouts start at the first valid frame;
* after ``recover_periods`` (20) periods of valid frames in a row the message
  is valid again: 200 ms, so an intermittent connector does not toggle modes.

Everything is a function of the frames and the time handed in (``now``, s);
nothing reads a clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from dbc.codec import COUNTER_SIGNAL, CRC_SIGNAL, MessageCodec
from dbc.e2e import E2EReceiver
from firmware_py.core.calfile import CalibrationError
from firmware_py.core.calibration import SupervisionCal
from firmware_py.core.signals import EcuMode

if TYPE_CHECKING:  # the annotation only: the core runs no SecOC of its own, the node passes its own in
    from dbc.secoc import SecOC

NEVER, OK, MISSING, FAILED = "never", "ok", "missing", "failed"


@dataclass
class MessageSupervisor:
    codec: MessageCodec
    period_s: float
    action: str                      # "safe_stop" | "substitute"
    e2e: E2EReceiver
    signals: tuple[str, ...]         # the input signals this message carries
    last_valid_t: float | None = None
    valid_since: float | None = None  # start of the current run of valid frames
    status: str = NEVER
    timeouts: int = 0
    implausible: int = 0
    accepted: int = 0
    status_changes: int = 0


@dataclass
class SupervisionState:
    mode: int
    validity: int                    # bit i: input message i valid
    substitutes: dict[str, float] = field(default_factory=dict)
    stator_valid: tuple[bool, bool] = (True, True)
    cause: str = ""                  # the first message that is not ok


class InputSupervisor:
    def __init__(self, messages: tuple[MessageCodec, ...], cal: SupervisionCal, input_fields: set[str],
                 secoc: SecOC | None = None) -> None:
        self.cal = cal
        self.by_id: dict[int, MessageSupervisor] = {}
        self.order: list[MessageSupervisor] = []
        names = {m.name for m in messages}
        for n in (*cal.safe_stop, *cal.substitute):
            if n not in names:
                raise CalibrationError(f"supervision: '{n}' is not an input message of the DBC "
                                       f"(inputs: {', '.join(sorted(names))})")
        for m in messages:
            period = (m.cycle_time_ms or 10) / 1000.0
            action = "safe_stop" if m.name in cal.safe_stop else "substitute"
            sigs = tuple(s for s in m.signal_names if s in input_fields and s not in (CRC_SIGNAL, COUNTER_SIGNAL))
            ms = MessageSupervisor(m, period, action, E2EReceiver(m, secoc), sigs)
            self.by_id[m.frame_id] = ms
            self.order.append(ms)
        self.plausible = cal.plausible

    def reset(self) -> None:
        for ms in self.order:
            ms.e2e.reset()
            ms.last_valid_t = ms.valid_since = None
            ms.status = NEVER

    # -- frames --------------------------------------------------------------------------
    def on_frame(self, fid: int, data: bytes, now: float, values: dict[str, float]) -> bool:
        """Check a frame; if it is accepted, write its valid signals into ``values``.
        Returns whether the frame refreshed the message."""
        ms = self.by_id.get(fid)
        if ms is None:
            return False
        if ms.e2e.check(data, now) is not None:
            return False  # rejected as a whole, counted by reason in ms.e2e.rejected
        decoded = ms.codec.decode(data)
        plaus = self.plausible
        for name in ms.signals:
            v = decoded[name]
            rng = plaus.get(name)
            if v != v or (rng is not None and not (rng[0] <= v <= rng[1])):
                ms.implausible += 1  # not available or implausible: the frame does not count,
                return False         # every signal of the message keeps its last valid value
        for name in ms.signals:
            values[name] = decoded[name]
        ms.accepted += 1
        if ms.last_valid_t is None or now - ms.last_valid_t > ms.period_s * self.cal.miss_periods:
            ms.valid_since = now  # a new run of valid frames starts
        ms.last_valid_t = now
        return True

    # -- time ----------------------------------------------------------------------------
    def evaluate(self, now: float) -> SupervisionState:
        cal = self.cal
        bits = 0
        mode = EcuMode.NORMAL
        subs: dict[str, float] = {}
        cause = ""
        for i, ms in enumerate(self.order):
            p = ms.period_s
            if ms.last_valid_t is None:
                status = NEVER
            else:
                silent = now - ms.last_valid_t
                if silent > p * cal.fail_periods + 1e-9:
                    status = FAILED
                elif silent > p * cal.miss_periods + 1e-9:
                    status = MISSING
                elif ms.status in (MISSING, FAILED):
                    # valid again: only after a run of recover_periods periods
                    status = OK if now - (ms.valid_since or now) >= p * cal.recover_periods - 1e-9 else ms.status
                else:
                    status = OK
            if status != ms.status:
                if status in (MISSING, FAILED) and ms.status == OK:
                    ms.timeouts += 1
                ms.status_changes += 1
                ms.status = status
            if status == OK:
                bits |= 1 << i
                continue
            if not cause:
                cause = f"{ms.codec.name} {status}"
            if status == FAILED and ms.action == "safe_stop":
                mode = EcuMode.SAFE_STOP
            elif status == NEVER and ms.action == "safe_stop":
                if mode != EcuMode.SAFE_STOP:
                    mode = EcuMode.INIT  # not yet heard from since power-up: no torque, no fault
            elif mode == EcuMode.NORMAL:
                mode = EcuMode.DEGRADED
            if status == FAILED and ms.action == "substitute":
                for name in ms.signals:
                    if name in cal.substitutes:
                        subs[name] = cal.substitutes[name]
        front = self._named("INV_F_Temps")
        rear = self._named("INV_R_Temps")
        return SupervisionState(int(mode), bits, subs,
                                (front is None or front.status == OK, rear is None or rear.status == OK), cause)

    def _named(self, name: str) -> MessageSupervisor | None:
        return next((m for m in self.order if m.codec.name == name), None)

    # -- reporting -----------------------------------------------------------------------
    def counts(self) -> dict[str, dict[str, int]]:
        """Per message: rejected frames by reason, implausible frames, timeouts."""
        out = {}
        for ms in self.order:
            c = dict(ms.e2e.rejected)
            if ms.implausible:
                c["implausible"] = ms.implausible
            if ms.timeouts:
                c["timeout"] = ms.timeouts
            if c:
                out[ms.codec.name] = c
        return out

    def totals(self) -> dict[str, int]:
        t: dict[str, int] = {}
        for c in self.counts().values():
            for k, v in c.items():
                t[k] = t.get(k, 0) + v
        return t
