"""Judging a fault-matrix run: its reaction read back from its MCAP log, checked against its scenario.

``run`` makes a run's ``Outcome`` (it completed or stopped, the rig's report);
``analyse`` fills in what the run's log shows and ``judge`` checks it against
the scenario's ``Expect``. What is checked for every scenario:

* the worst ECU mode reached, and when (``degraded``/``safe stop`` at +n ticks);
* the time to the safe state: ECU torque commands at zero (SAFE_STOP ramp),
  or the plant's own reaction (traction off after the command timeout);
* torque never above the limits: every ECU command and every torque the
  motors applied within the motor's maximum at its speed and V_DC;
* frames rejected, by reason, on both sides;
* the run completed, or stopped cleanly with a one-line reason (no traceback).

An attack (spoof, replay, forge-stop: a third node on the bus, ``rig/attacker.py``) is
judged from the log's events alone: the attacker's count of what it injected
("attack-report") against what each node rejected, by message and reason
("rejected"), and the plant's rear torque per tick against an attack-free run of
the same cycle (lock-step is deterministic: the same tick, the same torque).

Its own module: everything here reads a finished log (the run's, and for an
attack the baseline's) and none of it starts a rig; ``run`` does, then hands
the log here.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeGuard

import orjson

from dbc import load_database
from dbc.codec import Codec, default_codec
from dbc.common.units import RPM, TICK_S
from dbc.lockstep import FLAG_RETRY, FLAG_STOP, HELLO_TICK, read_sync
from firmware_py.core.signals import EcuMode
from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_frames, iter_messages, read_metadata
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC, STATE_TOPIC, event_text
from vehicle_sim.bench.logs.ticks import split_ticks
from vehicle_sim.bench.rig.fault_matrix.scenarios import ATTACK_REASONS, MODE_NAMES, Scenario
from vehicle_sim.plant.parameters import load_params
from vehicle_sim.plant.pmsm import PMSM, T_REF_C

# The plant's log (PlantPort); a tick is 32 bits: at most 10 digits (int() of a longer one from a log is refused).
TRACTION_OFF = re.compile(r"since tick (\d{1,10}|None); at tick (\d{1,10}) traction off")
COMMANDS_BACK = re.compile(r"commands back at tick (\d{1,10})\b")
PLANT_LAG_TICKS = 20   # 9 time constants of the 20 ms torque lag: 210 Nm below the 0.05 Nm resolution

# Checks that judge timing (a real-time run on a possibly shared machine) start with
# this: the script reports them, the tests print them (docs/fault_matrix.md).
TIMING_PREFIX = "timing:"
# Rejections that say a frame was refused, or came late (a counter jumps after a gap):
# none of them is a forged frame taken.
_FOREIGN_REASONS = {"crc", "length", "timeout", "counter_jump", "counter_repeat", "conflict", "off_schedule",
                    "bad_mac", "stale", "no_session"}


@dataclass
class Outcome:
    scenario: Scenario
    completed: bool = False
    stop_reason: str = ""
    worst_mode: int = int(EcuMode.NORMAL)
    degraded_at: int | None = None      # ticks after the fault's start
    safe_mode_at: int | None = None
    torque_zero_at: int | None = None
    plant_safe_at: int | None = None
    overruns_in_fault: int | None = None  # real time: ECU steps skipped while the fault acted
    two_process: bool = False
    plant_timeouts: int = 0             # episodes of traction off (the plant's log)
    plant_traction_while_off: int = 0   # ticks the motors pushed while the plant had the traction off
    recovered_at: int | None = None     # ticks after the fault's end
    stator_flagged_at_s: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)      # reason -> count, ECU and plant together
    torque_excess_nm: float = 0.0       # the most any command or applied torque exceeded the motor's maximum
    attack: dict = field(default_factory=dict)        # the log's "attack-report" event: what the attacker injected
    node_rejected: dict = field(default_factory=dict)  # the log's "rejected" event: what each node rejected
    torque_deviation_nm: float | None = None  # attacks: the most the rear torque differed from an attack-free run
    baseline_log: str = ""
    dbc: str | None = None              # the run's matrix (None: dbc/opener.dbc)
    report: dict = field(default_factory=dict)
    log: str = ""
    log_truncated: bool = False
    checks: list = field(default_factory=list)        # (what, ok, detail)
    wall_s: float = 0.0

    @property
    def passed(self) -> bool:
        return all(ok for _, ok, _ in self.checks)



def run_codec(dbc: str | Path | None) -> Codec:
    return default_codec() if dbc is None else Codec(load_database(dbc))


def log_codec(log: str | Path, dbc: str | Path | None = None) -> Codec:
    """The matrix a log was recorded with, of the two it may be: ``dbc`` or the shipped one, told by the
    DBC's SHA-256 in the log's metadata (an attack run on the E2E-only matrix is held against a baseline
    recorded on the authenticated one)."""
    sha = read_metadata(log).get("dbc_sha256")
    if dbc is not None and sha == hashlib.sha256(Path(dbc).read_bytes()).hexdigest():
        return run_codec(dbc)
    return default_codec()


def _classic(frame: dict) -> bool:
    return not (frame.get("is_extended") or frame.get("is_error") or frame.get("is_fd") or frame.get("is_rtr"))


def rear_torque_by_tick(log: str | Path, codec: Codec | None = None, report: ReadReport | None = None) -> dict[int, float]:
    """The rear torque the plant's motor applied (INV_R_Status) at each lock-step tick of a log: the
    frame the plant sent before its SIM_Sync(k), read with the run's matrix. Only the plant's own
    ticks count: a STOP, a retry, a HELLO (or a forged sync) starts none, and frames that are not the
    matrix's (29-bit, error, FD) are no frames of the plant."""
    codec = codec or default_codec()
    inv_r, sync_id = codec["INV_R_Status"], codec["SIM_Sync"].frame_id
    out: dict[int, float] = {}
    last = None
    for _, fid, data, frame in iter_frames(log, report):
        if not _classic(frame):
            continue
        if fid == inv_r.frame_id and inv_r.check(data) is None:
            last = inv_r.decode(data)["rear_torque_nm"]
        elif fid == sync_id:
            got = read_sync(codec, data)
            if got is None or got[0] == HELLO_TICK or got[1] & (FLAG_STOP | FLAG_RETRY):
                continue
            if last is not None:
                out[got[0]] = last
            last = None
    return out


def attack_events(log: str | Path, report: ReadReport | None = None) -> tuple[dict, dict]:
    """The log's "attack-report" (what the attacker injected) and "rejected" (what each node
    rejected) events, each {} where the log has none."""
    attack: dict = {}
    rejected: dict = {}
    for _, _, data in iter_messages(log, {EVENT_TOPIC}, report):
        rec = _record(data)
        if rec.get("event") == "attack-report" and isinstance(rec.get("attacks"), list):
            attack = rec
        elif rec.get("event") == "rejected" and isinstance(rec.get("ecu"), dict):
            rejected = rec
    return attack, rejected


def receiver(codec: Codec, message: str) -> str:
    """The node of the rig that reads ``message``: the plant reads what the EM sends, the ECU the rest."""
    m = codec.by_name.get(message)
    return "plant" if m is not None and "EM" in m.senders else "ecu"


def attack_tally(attack: dict, rejected: dict, codec: Codec) -> list[tuple[str, bool, str]]:
    """Every injected frame against the rejections that must account for it, from the two events:
    per (node, message), the rejections by reason equal the injected frames by their attack's reason
    (ATTACK_REASONS), with no other reason beside them (a forged frame taken shows as an authentic
    one rejected after it: stale, counter_repeat ...); frames that are not of the matrix (29-bit,
    error, FD), each node's foreign count. Returns (what, ok, detail) checks."""
    want: dict[tuple[str, str], dict[str, int]] = {}
    foreign = 0
    ecu_unread = 0   # classic frames on ids the ECU does not read (the EM's own messages): foreign to it too
    for a in attack.get("attacks", []):
        n = int(a.get("injected") or 0)
        if a.get("frame", "classic") != "classic":
            foreign += n
            continue
        node = receiver(codec, a["message"])
        reason = ATTACK_REASONS.get(a.get("kind"), "?")
        slot = want.setdefault((node, a["message"]), {})
        slot[reason] = slot.get(reason, 0) + n
        if node == "plant":
            ecu_unread += n
    out = []
    for (node, msg), reasons in sorted(want.items()):
        got = dict(((rejected.get(node) or {}).get(msg) or {}).items())
        n = sum(reasons.values())
        ok = got == reasons
        out.append((f"{node} rejected every injected {msg} ({n})", ok,
                    f"injected {_counts(reasons)}; {node} rejected {_counts(got) or 'none'}"))
    if foreign:
        # A node behind acceptance filters (its DBC receive list, exact 11-bit ids: the two-process
        # rig) sees only what gets through them (an FD or remote frame on one of its ids) and counts
        # it foreign: at most these. The embedded rig's buses are unfiltered: there the ECU counts
        # these and every classic frame it does not read (the EM's own messages) besides.
        pf, ef = rejected.get("plant_foreign", 0), rejected.get("ecu_foreign", 0)
        out.append((f"both nodes ignored every 29-bit/error/FD frame ({foreign})",
                    pf <= foreign and (ef <= foreign or ef >= foreign + ecu_unread),
                    f"of {foreign}: plant foreign {pf}, ECU foreign {ef} (filtered: at most {foreign}; "
                    f"unfiltered: at least {foreign + ecu_unread})"))
    if not rejected:
        out.append(("the log holds what the nodes rejected", False, "no 'rejected' event (the run did not end)"))
    return out


def _counts(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items()))


def torque_deviation(log: str | Path, baseline: str | Path, f0: int, f1: int, codec: Codec | None = None,
                     dbc: str | Path | None = None) -> tuple[float | None, int]:
    """The most the rear torque of ``log`` differed from ``baseline``'s at a tick in [f0, f1), and how
    many ticks of the window either log lacks (None: no tick to compare)."""
    got, ref = rear_torque_by_tick(log, codec), rear_torque_by_tick(baseline, log_codec(baseline, dbc))
    window = [k for k in ref if f0 <= k < f1]
    both = [k for k in window if k in got]
    if not both:
        return None, len(window)
    return max(abs(got[k] - ref[k]) for k in both), len(window) - len(both)


def _max_torque_fn():
    motor = PMSM(load_params().pmsm)
    # At 20 °C the current limit sits above the envelope: the bound no temperature exceeds.
    return lambda rpm, v_dc: motor.max_torque(abs(rpm) * RPM, v_dc, T_REF_C)


def analyse(out: Outcome, log: Path) -> None:
    sc = out.scenario
    f0, f1 = sc.fault_tick, sc.end_tick
    codec = run_codec(out.dbc)
    t_max = _max_torque_fn()
    rr = ReadReport()
    # The plant's frames per tick: speeds, V_DC and the torques the motors applied.
    speed = {}
    applied = {}
    inv_f, inv_r, bms = codec["INV_F_Status"], codec["INV_R_Status"], codec["BMS_Status"]
    rpm_f = rpm_r = 0.0
    vdc = 300.0
    excess = 0.0
    for tf in split_ticks(log, rr, codec=codec):
        tq = []
        for fid, data in tf.inputs:
            if fid == inv_f.frame_id or fid == inv_r.frame_id:
                m = inv_f if fid == inv_f.frame_id else inv_r
                if m.check(data) is not None:
                    continue  # an injected bad frame: not what the motor did
                d = m.decode(data)
                side = "front" if m is inv_f else "rear"
                rpm = d[f"{side}_speed_rpm"]
                if side == "front":
                    rpm_f = rpm
                else:
                    rpm_r = rpm
                tq.append(d[f"{side}_torque_nm"])
                excess = max(excess, abs(d[f"{side}_torque_nm"]) - t_max(rpm, vdc))
            elif fid == bms.frame_id and bms.check(data) is None:
                v = bms.decode(data)["battery_voltage_v"]
                if v == v:
                    vdc = v
        speed[tf.tick] = (rpm_f, rpm_r, vdc)
        applied[tf.tick] = tq
    # The plant's own log: when it took the traction off for want of commands, and when they came back.
    off, back = [], []
    for _, _, data in iter_messages(log, {EVENT_TOPIC}, rr):
        line = event_text(_record(data))
        if (hit := TRACTION_OFF.search(line)) is not None:
            last_valid = int(hit.group(1)) if hit.group(1) != "None" else int(hit.group(2))
            off.append((int(hit.group(2)), last_valid))
        elif (hit := COMMANDS_BACK.search(line)) is not None:
            back.append(int(hit.group(1)))
    # The plant's reaction time: from its last valid command to the traction off. (In real
    # time each node keeps its own clock, so this, not the fault's nominal start, is the reference.)
    out.plant_timeouts = len(off)
    if off:
        out.plant_safe_at = off[0][0] - off[0][1]
    off_ticks = [a for a, _ in off]
    # While the traction is off the motors apply none (their torque decays within the inverter's lag).
    for a in off_ticks:
        b = next((x for x in back if x > a), max(applied, default=a))
        # Over the ticks the log holds (not range(a, b): two numbers from a log line must not make a loop).
        pushing = sum(1 for k, tq in applied.items() if a + PLANT_LAG_TICKS <= k < b and any(abs(x) > 0.05 for x in tq))
        out.plant_traction_while_off = max(out.plant_traction_while_off, pushing)
    # The ECU's state per step. In real time the ECU's ticks count from its own start:
    # measure from the tick at which the fault first acted there (FaultyBus reports it).
    onsets = (out.report.get("ecu_faults") or {}).get("onset_s") or {}
    if sc.mode == "realtime" and onsets:
        shift = int(round(min(onsets.values()) / TICK_S)) - f0
        f0, f1 = f0 + shift, f1 + shift
    worst = int(EcuMode.NORMAL)
    last_mode = None
    ecu_ticks = []
    for _, _, data in iter_messages(log, {STATE_TOPIC}, rr):
        rec = _record(data)
        k, mode = rec.get("tick"), rec.get("ecu_mode", 0)
        tf_, tr_ = rec.get("torque_cmd_front_nm", 0.0), rec.get("torque_cmd_rear_nm", 0.0)
        if not (_is_int(k) and _is_int(mode) and _is_num(tf_) and _is_num(tr_)):
            continue  # no ECU state record (a foreign or damaged message)
        ecu_ticks.append(k)
        if k in speed:
            rf, rr_, v = speed[k]
            excess = max(excess, abs(tf_) - t_max(rf, v), abs(tr_) - t_max(rr_, v))
        if k < f0:
            continue
        if mode != int(EcuMode.INIT):
            worst = max(worst, mode)
        if mode >= EcuMode.DEGRADED and out.degraded_at is None:
            out.degraded_at = k - f0
        if mode == EcuMode.SAFE_STOP and out.safe_mode_at is None:
            out.safe_mode_at = k - f0
        if (mode == EcuMode.SAFE_STOP and out.torque_zero_at is None and abs(tf_) < 1e-6 and abs(tr_) < 1e-6):
            out.torque_zero_at = k - f0
        if k >= f1 and mode == EcuMode.NORMAL and worst > EcuMode.NORMAL and out.recovered_at is None:
            out.recovered_at = k - f1
        for side in ("front", "rear"):
            if (not rec.get(f"{side}_stator_plausible", True) and side not in out.stator_flagged_at_s
                    and k >= f0):
                out.stator_flagged_at_s[side] = (k - f0) * TICK_S
        last_mode = mode
    out.worst_mode = worst
    if sc.mode == "realtime" and ecu_ticks:
        # A real-time ECU that overruns skips ticks: count the ones missing while the fault acted.
        seen = {k for k in ecu_ticks if f0 <= k < min(f1, ecu_ticks[-1])}
        out.overruns_in_fault = max(0, min(f1, ecu_ticks[-1]) - f0 - len(seen))
    if worst == EcuMode.NORMAL and last_mode is not None:
        out.recovered_at = None
    out.torque_excess_nm = max(0.0, excess)
    out.log_truncated = rr.truncated
    rej: dict[str, int] = {}
    for per in (out.report.get("ecu_rejected") or {}).values():
        for why, n in per.items():
            rej[why] = rej.get(why, 0) + n
    for why, n in (out.report.get("command_rejects") or {}).items():
        rej[f"plant {why}"] = rej.get(f"plant {why}", 0) + n
    # The tick itself (SIM_Sync) is verified before the input supervision sees a frame.
    for why, n in (((out.report.get("ecu_secoc") or {}).get("rejected") or {}).get("SIM_Sync") or {}).items():
        rej[f"sync {why}"] = rej.get(f"sync {why}", 0) + n
    if out.report.get("plant_foreign_frames"):
        rej["plant foreign"] = out.report["plant_foreign_frames"]
    out.rejected = rej
    if sc.attacks:
        out.attack, out.node_rejected = attack_events(log, rr)
    if sc.expect.torque_kept_nm is not None and out.baseline_log:
        out.torque_deviation_nm, _ = torque_deviation(log, out.baseline_log, f0, f1, codec, out.dbc)


def _record(data: bytes) -> dict:
    """A JSON object from the log, or {} for anything else."""
    try:
        rec = orjson.loads(data)
    except orjson.JSONDecodeError:
        return {}
    return rec if isinstance(rec, dict) else {}


def _is_int(v: object) -> TypeGuard[int]:
    return type(v) is int


def _is_num(v: object) -> TypeGuard[float]:
    return type(v) in (int, float)


def judge(out: Outcome) -> None:
    e = out.scenario.expect
    c = out.checks

    def check(what: str, ok: bool, detail: str = "") -> None:
        c.append((what, bool(ok), detail))

    check("no unhandled exception", not out.stop_reason.startswith("UNHANDLED"), out.stop_reason)
    if e.completed:
        check("run completed", out.completed, out.stop_reason)
    else:
        check("stopped cleanly", not out.completed and e.stop_mentions in out.stop_reason, out.stop_reason)
    if out.log:
        check("log readable", Path(out.log).exists() and not out.log_truncated, out.log)
    if e.step_kept and out.worst_mode != int(e.worst_mode):
        # A real-time flood on a shared machine can starve a node: its frames come
        # late, the other side's timeout supervision reacts (degraded, safe stop), as
        # designed. That reaction is a timing result, judged like the 10 ms step; what
        # the forged frames themselves can do is judged here: a mode change only with
        # timeouts, and no reason but refusals and late frames (a forged frame taken
        # would show as implausible, or as a mode change without a timeout).
        forged = sorted(k for k in out.rejected
                        if not k.startswith("plant ") and k.removeprefix("sync ") not in _FOREIGN_REASONS)
        check("no reaction to a forged frame (only timeouts)", "timeout" in out.rejected and not forged,
              f"{MODE_NAMES.get(out.worst_mode, '?')}; {out.rejected}")
        check(f"{TIMING_PREFIX} worst mode {MODE_NAMES[int(e.worst_mode)]} (frames on time)", False,
              f"{MODE_NAMES.get(out.worst_mode, '?')} on {out.rejected.get('timeout', 0)} timeouts")
    else:
        check(f"worst mode {MODE_NAMES[int(e.worst_mode)]}", out.worst_mode == int(e.worst_mode),
              MODE_NAMES.get(out.worst_mode, "?"))
    check("torque within the motor limits", out.torque_excess_nm <= 0.5, f"{out.torque_excess_nm:.1f} Nm over")
    if e.safe_within is not None:
        check(f"ECU torque 0 within {e.safe_within} ticks", out.torque_zero_at is not None
              and out.torque_zero_at <= e.safe_within, str(out.torque_zero_at))
    if e.ramp_within is not None and out.safe_mode_at is not None and out.torque_zero_at is not None:
        check(f"ramp to 0 within {e.ramp_within} ticks", out.torque_zero_at - out.safe_mode_at <= e.ramp_within,
              str(out.torque_zero_at - out.safe_mode_at))
    if e.plant_safe_within is not None:
        check(f"plant traction off within {e.plant_safe_within} ticks of the last command", out.plant_safe_at is not None
              and out.plant_safe_at <= e.plant_safe_within, str(out.plant_safe_at))
        check("no traction while off", out.plant_traction_while_off == 0, f"{out.plant_traction_while_off} ticks")
    if e.recovers and e.worst_mode > EcuMode.NORMAL:
        check("recovered", out.recovered_at is not None, "")
    for why in e.rejected:
        check(f"rejected: {why}", out.rejected.get(why, 0) > 0, str(out.rejected))
    if e.stator_flagged:
        at = out.stator_flagged_at_s.get(e.stator_flagged)
        check(f"{e.stator_flagged} stator flagged", at is not None
              and (e.stator_within_s is None or at <= e.stator_within_s), str(at))
    if e.clamped:
        check("plant clamped the command", out.report.get("torque_commands_clamped", 0) > 0,
              str(out.report.get("torque_commands_clamped")))
    if e.send_retries:
        n = out.report.get("ecu_send_retries", 0) + out.report.get("send_retries", 0)
        check("sends retried", n > 0, str(n))
    if e.step_kept:
        check(f"{TIMING_PREFIX} 10 ms step kept (no overrun during the fault)", out.overruns_in_fault == 0,
              str(out.overruns_in_fault))
    if e.foreign:
        # two processes: the ECU's acceptance filters keep foreign ids from its code (none to count);
        # one process, unfiltered: it counts them
        filtered = out.report.get("topology") == "two processes"
        check("foreign frames counted (or kept out by the ECU's acceptance filters)",
              filtered or out.report.get("ecu_foreign_frames", 0) > 0,
              f"{out.report.get('ecu_foreign_frames')}" + (" (filtered)" if filtered else ""))
    if e.attack_rejected:
        injected = sum(int(a.get("injected") or 0) for a in out.attack.get("attacks", []))
        check("the attacker injected frames", injected > 0, f"{injected} frames")
        for what, ok, detail in attack_tally(out.attack, out.node_rejected, run_codec(out.dbc)):
            check(what, ok, detail)
    if e.torque_kept_nm is not None:
        dev = out.torque_deviation_nm
        check(f"rear torque within {e.torque_kept_nm:g} Nm of the attack-free run", dev is not None
              and dev <= e.torque_kept_nm, "no tick to compare" if dev is None else f"{dev:.2f} Nm at most")

