"""The ECU's side of the bus: frames -> ``Inputs``, ``Outputs`` -> frames.

Which frames the ECU reads and sends, their ids, layout and rates all come
from the DBC (``dbc.codec``): a message is an input when the EM is among its
signals' receivers, an output when the EM sends it. Signal names equal the
``Inputs`` / ``Outputs`` field names, so no list of names is kept here.
"""

from __future__ import annotations

from dataclasses import fields

from dbc.codec import COUNTER_SIGNAL, CRC_SIGNAL, XCP_MESSAGES, Codec, MessageCodec
from dbc.e2e import E2EReceiver
from dbc.lockstep import ack_data
from dbc.units import TICK_S
from firmware_py.signals import INPUT_FIELDS, Inputs, Outputs
from firmware_py.supervision import InputSupervisor, SupervisionState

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


class InputAssembler:
    """Keeps the latest valid value of every input signal; ``inputs(now)`` is one snapshot.

    With a supervision calibration every frame goes through the supervisor
    first (E2E, plausibility; rejected as a whole or not at all), and the
    snapshot carries the supervision's verdict and substitutes."""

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
        return Inputs(**v)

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
