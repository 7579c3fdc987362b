"""The ECU's side of the bus: frames -> ``Inputs``, ``Outputs`` -> frames.

Which frames the ECU reads and sends, their ids, layout and rates all come
from the DBC (``dbc.codec``): a message is an input when the EM is among its
signals' receivers, an output when the EM sends it. Signal names equal the
``Inputs`` / ``Outputs`` field names, so no list of names is kept here.
"""

from __future__ import annotations

from dataclasses import fields

from dbc.bus.filters import receive_ids as dbc_receive_ids
from dbc.codec import AUTHENTIC_BYTES, COUNTER_SIGNAL, CRC_SIGNAL, XCP_MESSAGES, Codec, MessageCodec
from dbc.common.units import TICK_S
from dbc.e2e import E2EReceiver
from dbc.lockstep import ack_data, period_ticks
from firmware_py.core.signals import INPUT_FIELDS, Inputs, Outputs
from firmware_py.core.supervision import InputSupervisor, SupervisionState

NODE = "EM"
_BOOL_FIELDS = {f.name for f in fields(Inputs) if f.type in ("bool", bool)}
_INT_FIELDS = {f.name for f in fields(Inputs) if f.type in ("int", int)}


def input_messages(codec: Codec) -> tuple[MessageCodec, ...]:
    """Messages with at least one signal the EM receives (sync frames excepted)."""
    out = []
    for m in codec.messages:
        if NODE in m.senders or m.name == "SIM_Sync":
            continue
        sigs = {s.name for s in m.signals} - {CRC_SIGNAL, COUNTER_SIGNAL}
        if sigs & set(INPUT_FIELDS):
            out.append(m)
    return tuple(out)


def output_messages(codec: Codec) -> tuple[MessageCodec, ...]:
    """What the EM sends after a step (the ack, the handshake and XCP's answers are sent on their own)."""
    return tuple(m for m in codec.messages if NODE in m.senders and m.name != "EM_Ack" and not m.handshake
                 and m.name not in XCP_MESSAGES)


def receive_ids(codec: Codec, xcp: bool = False) -> set[int]:
    """The ids the EM reads: the DBC's receive list of the EM (its inputs, SIM_Sync, the plant's
    handshake frame), XCP's command id only with an XCP slave. The ECU's acceptance filters
    (dbc.bus.opening.open_bus ``consumes``): a frame on any other id never reaches its code."""
    ids = dbc_receive_ids(codec, (NODE,))
    if not xcp and "XCP_Cmd" in {m.name for m in codec.messages}:
        ids.discard(codec["XCP_Cmd"].frame_id)
    return ids


# The MAC checks a flood on an authenticated id can make the ECU do: per id, per tick (and per
# 10 ms of wall time, for a lock-step tick that does not come), at most CMAC_NEAR frames whose
# freshness byte is one of the next CMAC_NEAR_FV counters (the tick's genuine frame is one of
# them unless frames were lost) and CMAC_FAR others are verified; a frame past that is dropped
# unverified and counted. A forged frame costs up to ~6 CMACs (the acceptance window, then the
# stale test): bounded at (CMAC_NEAR + CMAC_FAR) x 6 per id and tick, ~0.6 ms on a host.
CMAC_NEAR = 4
CMAC_NEAR_FV = 4
CMAC_FAR = 2


class CmacBudget:
    """Which frames on authenticated ids get their MAC verified this tick (see CMAC_NEAR)."""

    def __init__(self, codec: Codec, secoc) -> None:
        self.secoc = secoc
        self.secured = {m.frame_id for m in codec.messages if m.secured} if secoc is not None else set()
        self.tick: int | None = None
        self.t0 = 0.0
        self.near: dict[int, int] = {}
        self.far: dict[int, int] = {}
        self.dropped: dict[int, int] = {}    # frames dropped unverified over the budget, by id

    def admit(self, fid: int, data: bytes, tick: int, now: float) -> bool:
        """Whether to verify this frame (``now``: monotonic seconds)."""
        if fid not in self.secured:
            return True
        secoc = self.secoc
        st = secoc.rx.get(fid) if secoc.session is not None else None
        if st is None or len(data) <= AUTHENTIC_BYTES:
            return True  # no session (refused at once, no MAC computed) or too short (refused by its length)
        if tick != self.tick or now - self.t0 >= TICK_S:
            self.tick, self.t0 = tick, now
            self.near.clear()
            self.far.clear()
        near = 1 <= ((data[AUTHENTIC_BYTES] - st.latest) & 0xFF) <= CMAC_NEAR_FV
        used, cap = (self.near, CMAC_NEAR) if near else (self.far, CMAC_FAR)
        n = used.get(fid, 0)
        if n >= cap:
            self.dropped[fid] = self.dropped.get(fid, 0) + 1
            return False
        used[fid] = n + 1
        return True


# Lock-step: the most frames one E2E-only id may bring in one tick before the tick is judged a
# conflict without looking further (the plant sends one; a flood brings more: memory stays bounded).
MAX_TICK_FRAMES = 8


class InputAssembler:
    """Keeps the latest valid value of every input signal; ``inputs(now)`` is one snapshot.

    With a supervision calibration every frame goes through the supervisor
    first (E2E, plausibility; rejected as a whole or not at all), and the
    snapshot carries the supervision's verdict and substitutes.

    Lock-step arbitration (``hold`` and ``take_tick``). E2E - a CRC-8 and a 4-bit alive
    counter - guards against faults, not against a node that sends: a random payload on an
    E2E-only id passes the CRC once in 256, a forger's that knows the matrix every time, and the
    counter cannot tell either from the sender (a frame taken may move or resynchronise it, so that
    the next one, forged or genuine, passes or not). In lock-step the plant sends a message of
    n ticks' period once in the ticks k with k mod n = 0 and in no other (dbc.lockstep), so the
    frames of one id are kept until the tick's SIM_Sync (authenticated) and judged together:

    * in a tick the message is not due in, every frame of it is refused (``off_schedule``);
    * two different frames that pass length and CRC are a conflict: none is taken and the
      counter is not touched (``conflict``; the signals keep their last value) - which of them
      the sender sent, E2E cannot say;
    * otherwise (one such frame, its identical copies, frames that fail the check) every frame
      goes through the check in its order, as on arrival, and is counted as then.

    A refused tick's frames that fail length or CRC are counted for that, as on arrival.

    A forged frame then moves an input only in a tick whose genuine frame was lost (a node's full
    receive queue). A frame late by a fault lands in another tick: outside its schedule, or
    beside that tick's frame - refused, so that the message times out as if lost. Real time has
    no tick the plant keeps to, and takes every frame on arrival."""

    def __init__(self, codec: Codec, supervision=None, secoc=None) -> None:
        self.codec = codec
        self.secoc = secoc
        self.messages = input_messages(codec)
        self.by_id = {m.frame_id: m for m in self.messages}
        self.values: dict[str, float] = {f.name: getattr(Inputs(), f.name) for f in fields(Inputs)}
        self._fields = {m.frame_id: tuple(n for n in m.signal_names if n in self.values) for m in self.messages}
        self.received = {m.frame_id: 0 for m in self.messages}
        self.supervisor = InputSupervisor(self.messages, supervision, set(INPUT_FIELDS), secoc) if supervision else None
        # Without a supervision calibration the frames are still checked (E2E, SecOC): never used unverified.
        self._e2e = {m.frame_id: E2EReceiver(m, secoc) for m in self.messages} if not supervision else {}
        self.state: SupervisionState | None = None
        sup = self.supervisor
        self._receivers: dict[int, E2EReceiver] = (   # where each input's refusals are counted
            {fid: ms.e2e for fid, ms in sup.by_id.items()} if sup is not None else self._e2e)
        # E2E-only inputs, held in lock-step, with their period in ticks (as the plant's schedule has it)
        self._held_period = {m.frame_id: period_ticks(m.cycle_time_ms)
                             for m in self.messages if m.protected and not m.secured}
        self._held: dict[int, list[bytes]] = {}
        self._overflow: dict[int, int] = {}

    def accepts(self, frame_id: int) -> bool:
        return frame_id in self.by_id

    def update(self, frame_id: int, data: bytes, now: float = 0.0) -> bool:
        """Take in a frame; returns whether it was accepted."""
        m = self.by_id.get(frame_id)
        if m is None:
            return False
        self.received[frame_id] += 1
        if self.supervisor is not None:
            return self.supervisor.on_frame(frame_id, data, now, self.values)
        if self._e2e[frame_id].check(data, now) is not None:
            return False
        decoded = m.decode(data)
        vals = self.values
        for name in self._fields[frame_id]:
            vals[name] = decoded[name]
        return True

    def hold(self, frame_id: int, data: bytes) -> bool:
        """Lock-step: keep a frame of an E2E-only input for ``take_tick``; False (nothing kept) for
        any other id, whose frame the caller takes with ``update``."""
        if frame_id not in self._held_period:
            return False
        frames = self._held.setdefault(frame_id, [])
        if len(frames) < MAX_TICK_FRAMES:
            frames.append(data)
        else:
            self._overflow[frame_id] = self._overflow.get(frame_id, 0) + 1
        return True

    def drop_held(self) -> None:
        """Real time takes frames on arrival: nothing a lock-step run held is judged."""
        self._held.clear()
        self._overflow.clear()

    def take_tick(self, tick: int, now: float) -> bool:
        """Lock-step, at the SIM_Sync of ``tick``: the frames held since the last one, judged (see the
        class) and taken at ``now``, the time they were stamped with on arrival; returns whether
        every frame was accepted."""
        held, self._held = self._held, {}
        overflow, self._overflow = self._overflow, {}
        ok = True
        for fid, frames in held.items():
            extra = overflow.get(fid, 0)
            check = self.by_id[fid].check
            faults = [check(d) for d in frames]     # length and CRC: None for a frame that passes
            why = None
            if tick % self._held_period[fid]:
                why = "off_schedule"
            elif extra or len({d for d, f in zip(frames, faults) if f is None}) > 1:
                why = "conflict"
            if why is None:
                for d in frames:
                    ok = self.update(fid, d, now) and ok
                continue
            # Refused as a whole: a frame that fails length or CRC is counted for that, as on arrival
            # (EM_Diag's counts do not move); the rest, and the frames past MAX_TICK_FRAMES, for ``why``.
            rej = self._receivers[fid].rejected
            for f in faults:
                rej[f or why] = rej.get(f or why, 0) + 1
            if extra:
                rej[why] = rej.get(why, 0) + extra
            self.received[fid] += len(frames) + extra
            ok = False
        return ok

    def inputs(self, now: float = 0.0) -> Inputs:
        v = dict(self.values)
        if self.supervisor is not None:
            st = self.state = self.supervisor.evaluate(now)
            v.update(st.substitutes)
            v["supervision_mode"] = st.mode
            v["front_stator_valid"], v["rear_stator_valid"] = st.stator_valid
        for k in _BOOL_FIELDS:
            x = v[k]
            v[k] = bool(x) if x == x else False
        for k in _INT_FIELDS:
            x = v[k]
            v[k] = int(x) if x == x else -1
        return Inputs(**v)  # type: ignore[arg-type]  # v holds each field's type (made so just above)

    def validity(self) -> int:
        return self.state.validity if self.state is not None else (1 << len(self.messages)) - 1


class OutputEncoder:
    """Encodes the ECU's frames due at a tick, with alive counters and CRC, or freshness and MAC
    for an authenticated message (from the DBC; ``secoc`` signs)."""

    def __init__(self, codec: Codec, secoc=None) -> None:
        self.codec = codec
        self.secoc = secoc
        self.messages = output_messages(codec)
        self.counters = {m.frame_id: 0 for m in self.messages}
        self.ack = codec["EM_Ack"]
        self.sent = {m.frame_id: 0 for m in self.messages}
        self.sent[self.ack.frame_id] = 0
        self._names = tuple(f.name for f in fields(Outputs))   # dataclasses.fields() per tick cost a dict's worth
        self._plan = tuple((m, self.period_ticks(m)) for m in self.messages)

    def period_ticks(self, m: MessageCodec) -> int:
        return max(1, int(round(m.cycle_time_ms / 1000.0 / TICK_S))) if m.cycle_time_ms else 1

    def frames(self, out: Outputs, extra: dict[str, float], tick: int) -> list[tuple[int, bytes]]:
        """(id, data) of every output message due at ``tick``."""
        values = {n: getattr(out, n) for n in self._names}
        values.update(extra)
        result = []
        for m, period in self._plan:
            if tick % period:
                continue
            c = self.counters[m.frame_id]
            data = m.encode(values, c)
            if m.secured:
                if self.secoc is None or self.secoc.session is None:
                    continue  # no freshness session: an unauthenticated command is never sent
                data = self.secoc.sign(m, data)
            result.append((m.frame_id, data))
            self.counters[m.frame_id] = (c + 1) % 16
            self.sent[m.frame_id] += 1
        return result

    def ack_frame(self, tick: int, ecu_mode: int) -> tuple[int, bytes]:
        self.sent[self.ack.frame_id] += 1
        return self.ack.frame_id, ack_data(self.codec, tick, ecu_mode, self.secoc)
