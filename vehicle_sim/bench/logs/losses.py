"""Frames missing from a log, found from the frames that are in it.

Every protected frame of the matrix carries a counter that its sender steps by one per
frame: the E2E alive counter (4 bits, ``dbc.e2e``) or the SecOC freshness value's low
byte (``dbc.secoc``). A recorder, a replay or an analysis that sees a counter jump by
more than one knows that frames of that id were sent and are not in its hands - lost at
the recorder's full receive queue, or never sent by a node whose faults drop frames on
purpose. ``CounterGaps`` counts them per id; one gap longer than the counter's modulus
(16 or 256 frames) is read off the time between the two frames as well (their log times,
or their ticks where the caller has no time in 10 ms steps), so an 11 s hole in a 10 ms
message is not taken for 7 frames. A repeated counter (a retried tick's ack,
a copied frame) is no gap; a counter that goes back by a few is a copy or a replay, not
a gap either (a copy of an old frame would otherwise read as 13 of 16 frames lost).

Pure: no clock, no bus; the caller says which tick each frame belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dbc.codec import AUTHENTIC_BYTES, Codec
from dbc.common.units import TICK_S
from dbc.e2e import COUNTER_MODULO

TICK_NS = round(TICK_S * 1e9)
FV_MODULO = 256  # the freshness value's low byte, carried in a secured frame
MAX_GAP_TICKS_KEPT = 10_000
"""Ticks with missing frames a watcher lists (the count goes on): a log that lost more is
damaged throughout, and a hostile one must not make a reader hold a list of millions."""
BACKWARD = 4
"""A counter that steps back by at most this many is a copy or a replay of a recent frame
(an attacker, a duplicating link), not 12-15 frames lost."""


MAX_EVIDENCE_S = 60.0
"""s: the longest time between two frames of an id that is read as frames lost (a run's longest
valid silence is the fault matrix's 0.5 s bus-down; a minute is a damaged log or a forged tick)."""


def _evidence(period: int, tick0: int | None, tick1: int | None, t0: int | None, t1: int | None) -> int | None:
    """Frames of a message of ``period`` ticks that the time (or, without times, the ticks) between two
    of them says were sent in between; None where neither says anything believable."""
    if t0 is not None and t1 is not None:
        dt = t1 - t0
        if dt <= 0 or dt > MAX_EVIDENCE_S * 1e9:
            return None
        return round(dt / (TICK_NS * period)) - 1
    if tick0 is not None and tick1 is not None:
        d = tick1 - tick0
        if d <= 0 or d * TICK_NS > MAX_EVIDENCE_S * 1e9:
            return None
        return d // period - 1
    return None


@dataclass
class Gap:
    frame_id: int
    missing: int
    tick: int | None     # where the frame after the gap was seen
    since: int | None    # the tick of the frame before the gap


@dataclass
class CounterGaps:
    """Counter continuity per frame id, fed the frames of a log or a bus in their order."""

    codec: Codec
    missing: int = 0                      # frames known missing, all ids
    by_id: dict = field(default_factory=dict)      # frame id -> frames missing
    ticks: set = field(default_factory=set)        # ticks that lack a frame (at most MAX_GAP_TICKS_KEPT)
    ticks_over: int = 0                   # ticks with missing frames not listed (past the cap)

    def __post_init__(self) -> None:
        # id -> (where the counter is: ("e2e", byte, shift) or ("fv",), modulus, period in ticks)
        self._how: dict[int, tuple] = {}
        self._secured: set[int] = set()
        for m in self.codec.messages:
            period = max(1, round((m.cycle_time_ms or 10) / 10))
            if m.protected:
                shift = m._counter_shift
                self._how[m.frame_id] = (shift // 8, shift % 8, COUNTER_MODULO, period)
            elif m.secured:
                self._how[m.frame_id] = (AUTHENTIC_BYTES, 0, FV_MODULO, period)
                self._secured.add(m.frame_id)
        # id -> (counter, tick, time) of the sender's last frame, and a jump not yet confirmed
        self._last: dict[int, tuple[int, int | None, int | None]] = {}
        self._jump: dict[int, tuple[int, int | None, int | None, int]] = {}   # id -> (counter, tick, time, frames)
        self._start: dict[int, tuple[int, int | None, int | None]] = {}   # id -> a first frame not yet continued
        self._refused: set[int] = set()   # ids with frames that fail the matrix's check (another node's)

    def reset(self, secured_only: bool = False) -> None:
        """A new run (every counter starts anew) or a new freshness session (the secured ones do)."""
        if secured_only:
            for fid in self._secured:
                self._last.pop(fid, None)
                self._jump.pop(fid, None)
                self._start.pop(fid, None)
        else:
            self.finish()
            self._last.clear()
            self._start.clear()

    def finish(self) -> None:
        """The end of the frames: a jump that no later frame could confirm is counted (a gap just
        before the end is as real as any)."""
        for fid, (_, tick, _, n) in list(self._jump.items()):
            if fid in self._refused:
                continue   # another node's frames are on this id: a jump nothing confirmed may be one of them
            self._count(fid, n, self._last[fid][1] if fid in self._last else None, tick)
        self._jump.clear()

    def see(self, fid: int, data: bytes, tick: int | None = None, t_ns: int | None = None) -> Gap | None:
        """One frame of id ``fid`` at ``tick`` (and time ``t_ns``, in a clock of 10 ms ticks: a log's
        time, a bus's receive time; None where there is none): the gap before it, once its counter
        says frames are missing.

        A jump of the counter is believed only when the sender's next frame continues from it: a
        copy of an old frame or a forgery on the id (a third node) jumps too, but the genuine
        sender's next frame then continues the old counter, and the odd frame is no gap at all."""
        how = self._how.get(fid)
        if how is None:
            return None
        byte, shift, modulo, period = how
        if len(data) <= byte:
            return None   # a frame too short for its counter: its receiver refuses it whole
        c = (data[byte] >> shift) & (modulo - 1)
        last = self._last.get(fid)
        if last is None:
            # The sender's first frame: believed once the next one continues it. Before a run a babbling
            # node's frames may be the first on an id, and one in 256 passes a CRC; a counter started
            # from one would turn the genuine sender's first frames into a gap.
            start = self._start.get(fid)
            if start is not None and (c - start[0]) % modulo == 1:
                del self._start[fid]
                self._last[fid] = (c, tick, t_ns)
            else:
                m = self.codec.by_id.get(fid)
                if m is None or m.check(data) is None:
                    self._start[fid] = (c, tick, t_ns)
                else:
                    self._refused.add(fid)
            return None
        gap = None
        jump = self._jump.pop(fid, None) if self._jump else None
        if jump is None and (c - last[0]) % modulo == 1:
            # the next frame, soon after the last (nearly every frame of a log): the time or ticks
            # between cannot say that whole turns of the counter went by (the test below, short)
            lt, lk = last[2], last[1]
            if (t_ns is not None and lt is not None and 0 < t_ns - lt < (modulo - 0.5) * TICK_NS * period) or (
                    (t_ns is None or lt is None) and (tick is None or lk is None or tick - lk < modulo * period)):
                self._last[fid] = (c, tick, t_ns)
                return None
        m = self.codec.by_id.get(fid)
        if m is not None and m.check(data) is not None:
            # a frame its receivers refuse whole (a babbler's, one in 256 of which passes a CRC): no
            # sender's counter - checked here, off the path of the next frame, where it costs nothing
            self._refused.add(fid)
            if jump is not None:
                self._jump[fid] = jump
            return None
        if jump is not None and (c - jump[0]) % modulo == 1:
            # the frame after the jump continues it: the jump was the sender's, its frames are lost
            gap = self._count(fid, jump[3], last[1], jump[1])
            last = jump[:3]
        step = (c - last[0]) % modulo
        ev = _evidence(period, last[1], tick, last[2], t_ns)
        if step <= 1:
            # the next frame, or the same again (a retried tick's answer, a copy) - unless the
            # time between says whole turns of the counter went by unseen
            if ev is not None and ev >= modulo - 1:
                n = step - 1 + modulo * round((ev - step + 1) / modulo)
                if n > 0:
                    gap = self._count(fid, n, last[1], tick)
            self._last[fid] = (c, tick, t_ns)
            return gap
        if step >= modulo - BACKWARD and (ev is None or ev < step - 1):
            return gap   # a copy of a recent frame: the sender's counter is still where it was
        n = step - 1
        if ev is not None and ev > n:
            n += modulo * round((ev - n) / modulo)   # whole turns the time between says were sent too
        self._jump[fid] = (c, tick, t_ns, n)   # believed when the next frame continues from it
        return gap

    def _count(self, fid: int, n: int, since: int | None, tick: int | None) -> Gap:
        self.missing += n
        self.by_id[fid] = self.by_id.get(fid, 0) + n
        if tick is not None:
            self._mark(since, tick, n)
        return Gap(fid, n, tick, since)

    def _mark(self, since: int | None, tick: int, n: int) -> None:
        """The ticks the ``n`` missing frames belonged to, spread evenly between the two seen; at most
        MAX_GAP_TICKS_KEPT are listed (the rest only counted), whatever ``n`` a log claims."""
        if since is None or tick <= since + 1:
            lost, count = iter((tick,)), 1
        else:
            span = tick - since
            count = min(n, span - 1)
            if count >= span - 1:
                lost = iter(range(since + 1, tick))
            else:
                lost = (since + max(1, min(span - 1, round(span * (i + 1) / (count + 1)))) for i in range(count))
        room = MAX_GAP_TICKS_KEPT - len(self.ticks)
        done = 0
        for t in lost:
            if room <= 0:
                break
            done += 1
            if t not in self.ticks:
                self.ticks.add(t)
                room -= 1
        self.ticks_over += count - done

    @property
    def tick_count(self) -> int:
        return len(self.ticks) + self.ticks_over


def tick_ranges(ticks, limit: int = 8) -> str:
    """``1200-1204, 3011, ...`` for a set of ticks: the first ``limit`` runs of consecutive ticks."""
    runs: list[list[int]] = []
    for t in sorted(ticks):
        if runs and t == runs[-1][1] + 1:
            runs[-1][1] = t
        else:
            runs.append([t, t])
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:limit])
    return text + (f", ... ({len(runs) - limit} more runs)" if len(runs) > limit else "")


@dataclass
class Completeness:
    """What a log lacks: frames its counters say were sent (``losses``), ticks with no sync at all,
    and what its recorder counted itself (the ``opener.recording`` metadata)."""

    gap_frames: int = 0             # frames missing by the counters of the frames that are there
    gap_ticks: set = field(default_factory=set)
    gap_ticks_over: int = 0
    lost_ticks: list = field(default_factory=list)   # (first, last): runs of ticks without a sync
    lost_tick_count: int = 0
    kernel_drops: int = 0           # frames the recorder's kernel queue dropped (its own count)
    faults: str = ""                # the run injected faults: counter gaps are what they did on purpose

    @property
    def incomplete(self) -> bool:
        """Frames of the run are missing. The recorder's queue dropping frames is not that alone: on a
        bus with another node (a babbler) its frames are dropped too, and the rig's frames all carry
        counters (E2E or freshness; the handshakes make every later frame verify or not) - when none
        of them lacks one, what was dropped was another node's. (An ECU frame without a counter that
        was dropped is still seen: the replay produces it and finds none.) With faults that drop
        frames on purpose, counter gaps prove nothing, and drops then make the log incomplete."""
        gaps = self.gap_frames > 0 or self.lost_tick_count > 0
        if self.kernel_drops:
            return gaps or bool(self.faults)
        return not self.faults and gaps

    def _union(self) -> tuple[set, int]:
        """The ticks that lack frames (both kinds; at most MAX_GAP_TICKS_KEPT listed), and how many more."""
        ticks = set(self.gap_ticks)
        over = self.gap_ticks_over
        for a, b in self.lost_ticks:
            room = max(0, MAX_GAP_TICKS_KEPT - len(ticks))
            ticks.update(range(a, min(b, a + room - 1) + 1))
            over += max(0, (b - a + 1) - room)
        return ticks, over

    @property
    def tick_count(self) -> int:
        ticks, over = self._union()
        return len(ticks) + over

    def ranges(self) -> str:
        return tick_ranges(self._union()[0])

    def line(self) -> str | None:
        """The one line that says what the log lacks, or None."""
        parts = []
        if self.gap_frames:
            parts.append(f"{self.gap_frames} frames missing by their counters")
        if self.lost_tick_count:
            parts.append(f"{self.lost_tick_count} ticks with no sync at all")
        if self.kernel_drops:
            parts.append(f"{self.kernel_drops} frames dropped at the recorder's receive queue"
                         + ("" if self.incomplete else " (by their counters none of the rig's: another node's)"))
        if not parts:
            return None
        where = f" at {self.tick_count} ticks ({self.ranges()})" if self.tick_count else ""
        why = (f"; the run injected faults ({self.faults[:80]}), which drop frames on purpose"
               if self.faults and not self.kernel_drops else "")
        return ", ".join(parts) + where + why
