"""Walking a lock-step log tick by tick: one reading of ``SIM_Sync`` for every reader of a log.

In lock-step the plant's ``SIM_Sync(k)`` starts tick k: the plant's frames
before it are the ECU's inputs for step k, the ECU's frames after it (up to its
``EM_Ack(k)``) are its answer. A ``HELLO`` sync starts a new run, a retried
sync repeats a tick, a ``STOP`` sync ends the run. ``TickClock`` classifies
each sync and keeps the log's tick count and the ticks it never saw (a lossy
recorder); ``split_ticks`` cuts a whole log into ``TickFrames``. Replay and
the fault matrix use ``split_ticks``; the distance analysis of chapter 5,
which walks the frames in order and only needs the current tick, feeds its
syncs to a ``TickClock``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from dbc.codec import XCP_MESSAGES, default_codec
from dbc.common.units import TICK_S
from dbc.lockstep import FLAG_RETRY, FLAG_STOP, HELLO_TICK, read_ack, read_sync
from vehicle_sim.bench.logs.authenticity import LogAuthenticity
from vehicle_sim.bench.logs.losses import Completeness, CounterGaps
from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_frames, read_metadata
from vehicle_sim.bench.logs.mcap_schema import RECORDING_METADATA
from vehicle_sim.bench.logs.mcap_writer import MAX_TICK_JUMP

HELLO, TICK, RETRY, STOP = "hello", "tick", "retry", "stop"
TICK_NS = round(TICK_S * 1e9)

# What a log's times may do before a reader stops believing them (a tick is 32 bits, a log time
# 64: one corrupted value could otherwise size an array, or a real-time replay's sleep):
MAX_RUN_S = 6 * 3600.0
"""s: the longest run a reader follows, on either clock: a course run is 80-220 s and the longest
shipped cycle 2474 s; 6 h is 8.7x that (2.16 million 10 ms steps, 17 MB a float array)."""
MAX_GAP_S = 60.0
"""s: the longest a log's time may jump between two frames it uses: the longest gap a valid run
shows is the fault matrix's 0.5 s bus-down; a minute of silence is a damaged or spliced log."""


@dataclass
class TickClock:
    """The lock-step tick of a log, fed its ``SIM_Sync`` frames in log order."""

    tick: int | None = None        # the last tick started (HELLO excluded, retries not counted twice)
    seen: int = 0                  # syncs that started or stopped a tick
    missing: int = 0               # ticks between two syncs that the log does not hold
    worst_gap: tuple[int, int] = (0, 0)   # (missing ticks, at tick)
    missing_ticks: list = field(default_factory=list)   # (first, last) of each run of ticks not held

    def on_sync(self, tick: int, flags: int) -> str:
        """HELLO, TICK, RETRY or STOP for one sync; TICK and STOP move the clock (a STOP names the tick the run ended at)."""
        if tick == HELLO_TICK:
            return HELLO
        if flags & FLAG_RETRY:
            return RETRY
        if self.tick is not None and tick > self.tick + 1:
            gap = tick - self.tick - 1
            self.missing += gap
            self.worst_gap = max(self.worst_gap, (gap, tick))
            if len(self.missing_ticks) < 10_000:
                self.missing_ticks.append((self.tick + 1, tick - 1))
        self.tick = tick
        self.seen += 1
        return STOP if flags & FLAG_STOP else TICK


@dataclass
class TickFrames:
    tick: int
    inputs: list = field(default_factory=list)     # (id, data) before this sync
    ecu: list = field(default_factory=list)        # (id, data) the ECU sent for this tick (acks excluded)
    t_ns: int = 0                                  # log time of the sync
    new_run: bool = False                          # a HELLO came before this tick
    input_times: list = field(default_factory=list)
    acked: bool = False                            # the log holds the ECU's ack (the tick is complete)
    handshake: list = field(default_factory=list)  # (id, data) of the freshness handshakes (dbc.secoc) before it



def split_ticks(path: str | Path, report: ReadReport | None = None, clock: TickClock | None = None,
                codec=None, gaps: CounterGaps | None = None, tally: Counter | None = None,
                auth: LogAuthenticity | None = None) -> list[TickFrames]:
    """The log as a list of ticks (lock-step logs only); ``clock`` (if given) ends up with the log's tick count and gaps;
    ``codec``: the run's matrix where it was not the shipped one (``opener run --dbc``). ``gaps``: fed every
    frame with its tick, so it ends up with the frames the log lacks (vehicle_sim.bench.logs.losses);
    ``tally``: frames by what they are to a step (input, ecu, sync, ack, handshake, xcp, not_matrix, ...);
    ``auth``: what the log's senders can have sent (default: judged with the development keys); the same
    one ``gaps`` judges with. A sync counts only if it is genuine, as the live ECU took no tick from another."""
    clock = clock if clock is not None else TickClock()
    codec = codec if codec is not None else default_codec()
    auth = auth if auth is not None else LogAuthenticity(codec)
    secured = auth.secured
    sync_id, ack_id = codec["SIM_Sync"].frame_id, codec["EM_Ack"].frame_id
    # A frame's role by one look-up (a full NEDC log: 1.35 million frames); None: a plant input.
    role: dict[int, str] = {m.frame_id: "ecu" for m in codec.messages if "EM" in m.senders}
    role[sync_id], role[ack_id] = "sync", "ack"
    role.update({m.frame_id: "hs" for m in codec.messages if m.handshake})   # (checked first before)
    # XCP (a calibration tool's commands, the EM's answers and DAQ data): neither an input of a step nor an
    # output; what it changed is in /xcp/calibration, which replay applies.
    role.update({m.frame_id: "xcp" for m in codec.messages if m.name in XCP_MESSAGES})
    get_role = role.get
    hs_pending: list = []   # handshakes come before a run's HELLO: kept across it, for the next tick
    ticks: list[TickFrames] = []
    pending: list = []
    pending_t: list = []
    current: TickFrames | None = None
    new_run = False
    see = gaps.see if gaps is not None else None
    count = tally if tally is not None else Counter()
    t_sync = 0   # the log time of the last sync: a frame's tick is the sync's + its time after it, in 10 ms
    for t, fid, data, frame in iter_frames(path, report):
        if frame.get("is_extended") or frame.get("is_error") or frame.get("is_fd") or frame.get("is_rtr"):
            count["not_matrix"] += 1
            continue  # no frame of the matrix (the nodes ignore them too): never a tick, an input or a command
        kind = get_role(fid)
        count[kind or "input"] += 1
        # An authenticated frame that does not verify is no sender's (a forger's, a copy): judged once,
        # here, as each id's receiver keeps state. It stays in the ticks where it was on the bus - replay's
        # ECU refuses such an input as the live one did - but it is no tick, no ack and no counter.
        genuine = fid not in secured or auth.genuine(fid, data, t / 1e9)
        if see is not None and genuine and kind != "hs" and kind != "sync":
            # (a lock-step log's times are its ticks', a real-time log's the bus's: the same rule for both)
            see(fid, data, None if clock.tick is None else clock.tick + round((t - t_sync) / TICK_NS), t)
        if kind is None:
            pending.append((fid, data))
            pending_t.append(t)
        elif kind == "hs":
            hs_pending.append((fid, data))
            if auth.on_handshake(fid, data, t / 1e9) and gaps is not None:
                gaps.reset(secured_only=True)   # a new freshness session: the secured counters restart
        elif kind == "xcp":
            continue
        elif kind == "sync":
            got = read_sync(codec, data)
            if got is None:
                continue  # damaged or foreign: not a tick of the run
            if not genuine:
                count["sync_forged"] += 1
                continue  # it does not verify: the live ECU took no tick from it either
            if got[0] != HELLO_TICK and clock.tick is not None and abs(got[0] - clock.tick) > MAX_TICK_JUMP:
                count["sync_implausible"] += 1
                continue  # a tick a minute or more from the run's: forged or damaged, as the recorder judges it
            kind = clock.on_sync(*got)
            if see is not None and gaps is not None:   # (see: gaps.see)
                if kind == HELLO:
                    gaps.reset()
                else:
                    see(fid, data, got[0], t)
                    t_sync = t
            if kind == HELLO:
                new_run = True
                pending, pending_t = [], []
                current = None
                continue
            if kind != TICK:
                count["sync_" + kind] += 1
                continue
            tick = got[0]
            current = TickFrames(tick, pending, [], t, new_run, pending_t, handshake=hs_pending)
            ticks.append(current)
            pending, pending_t, new_run, hs_pending = [], [], False, []
        elif kind == "ack":
            ack = read_ack(codec, data) if genuine else None
            if current is not None and ack is not None and ack[0] == current.tick:
                current.acked = True
                current = None
            else:
                count["ack_unmatched"] += 1
        elif current is not None:  # the ECU's
            current.ecu.append((fid, data))
        else:
            count["ecu_outside_tick"] += 1
    if gaps is not None:
        gaps.finish()
    return ticks


def completeness(path, gaps: CounterGaps, clock: TickClock, meta: dict) -> Completeness:
    """What the log at ``path`` lacks: the counters' gaps and the clock's missing ticks of a walk of it
    (``gaps``, ``clock``), its recorder's own count, and the faults its run injected (``meta``)."""
    rec = read_metadata(path, RECORDING_METADATA)
    try:
        drops = max(0, int(rec.get("kernel_drops", "0")))
    except ValueError:
        drops = 0   # "None": a bus that reports no drops
    return Completeness(gaps.missing, set(gaps.ticks), gaps.ticks_over, list(clock.missing_ticks), clock.missing, drops,
                        str(meta.get("faults", "")))
