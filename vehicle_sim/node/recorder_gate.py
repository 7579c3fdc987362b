"""The lock-step gate: the plant does not run more than a few ticks ahead of the recorder.

A recorder reads the bus through a kernel receive queue. When it falls behind - the
machine is busy, a live view takes its CPU, an emulated guest is slow - the queue fills
and the kernel drops what does not fit: the log loses frames although every node sent
them. In lock-step the plant paces the run, so it can wait: the recorder (``opener
run``) writes the tick of each ``EM_Ack`` it has taken off the bus into a pipe, and the
plant starts tick k only once the recorder holds tick k - WINDOW. The queue then never
holds more than WINDOW + 1 ticks of frames (about 25 a tick; the recorder's queue holds
thousands), so no frame of the run can be dropped there, whatever the load: the run
slows down instead.

Why this design: the bus stays as it is (no new frame, no id for a recorder, nothing a
third node could forge or block - the pipe is the rig's own, inherited by the plant
alone), it costs one 4-byte write per tick and a read every few ticks, and the recorder
keeps recording from the bus, so a third node's frames (an XCP master, an attacker) are
in the log too. The alternative of nodes sending copies of their frames down their own
pipes would record what each node meant to send, not what was on the bus, and would
still need the bus for every other node.
"""

from __future__ import annotations

import os
import select
import struct
import time
from collections.abc import Callable

WINDOW = 4
"""Ticks the plant may be ahead of the recorder: enough that the recorder, on its own CPU,
never makes the nodes wait while it keeps up; small enough that the frames in flight
(about 25 a tick) fit any receive queue many times over."""
STALL_S = 60.0
"""s: a recorder that confirms nothing for this long is stuck (a dead disk): the plant says so
and drives on without waiting rather than hold the run forever (what the recorder then misses,
it counts); it waits again once the recorder confirms again."""
_TICK = struct.Struct("<I")


class RecorderGate:
    """The plant's end of the pipe: ``wait_for(k)`` returns once the recorder holds tick k."""

    def __init__(self, fd: int, window: int = WINDOW, stall_s: float = STALL_S,
                 log: Callable[[str], None] | None = None) -> None:
        self.fd = fd
        self.window = window
        self.stall_s = stall_s
        self.log = log or (lambda s: None)
        self.confirmed = -1
        self.waits = 0           # ticks the plant had to wait for the recorder
        self.waited_s = 0.0
        self.stalls = 0          # times the recorder confirmed nothing for stall_s (then not waited for)
        self.open = True         # the pipe is there (False: the recorder closed it, or it failed)
        self.waiting = True      # False after a stall, until the recorder confirms again
        self._limit = -1         # the last tick the plant has started: nothing later can be held
        self._buf = b""

    def before_tick(self, tick: int) -> None:
        """Called before the plant sends tick ``tick``'s frames (ticks ``tick - 1`` and before are sent)."""
        if not self.open:
            return
        self._limit = tick - 1
        self._read(0.0)   # every tick: the pipe never fills, whatever the recorder writes
        if not self.waiting:
            if self.confirmed >= tick - self.window:
                self.waiting = True   # the recorder keeps up again: wait for it again
            return
        if tick - self.window > self.confirmed:
            self.wait_for(tick - self.window)

    def wait_for(self, tick: int) -> None:
        t0 = time.monotonic()
        if self.confirmed >= tick:
            return
        self.waits += 1
        deadline = t0 + self.stall_s
        while self.open and self.confirmed < tick:
            rest = deadline - time.monotonic()
            if rest <= 0:
                self.log(f"sim: the recorder has confirmed no tick since {self.confirmed} for {self.stall_s:g} s; "
                         "driving on without waiting for it (what it misses, it counts)")
                self.stalls += 1
                self.waiting = False
                break
            self._read(rest)
        self.waited_s += time.monotonic() - t0

    def _read(self, timeout: float) -> None:
        try:
            ready, _, _ = select.select([self.fd], [], [], timeout)
            if not ready:
                return
            data = os.read(self.fd, 4096)
        except OSError as exc:
            self.log(f"sim: the recorder's pipe failed ({exc.strerror or exc}); driving on without it")
            self.open = False
            return
        if not data:
            self.open = False   # the recorder closed its end (it is gone): nothing left to wait for
            return
        buf = self._buf + data
        n = len(buf) // _TICK.size
        if n:
            # Believed up to the last tick this plant started: a confirmation of a later tick (a forged
            # EM_Ack the recorder took in) is no frame the recorder can hold.
            got = max(t for (t,) in _TICK.iter_unpack(buf[:n * _TICK.size]))
            self.confirmed = max(self.confirmed, min(got, self._limit))
        self._buf = buf[n * _TICK.size:]

    def report(self) -> dict:
        return {"window": self.window, "waits": self.waits, "waited_s": round(self.waited_s, 3),
                "confirmed": self.confirmed, "open": self.open, "stalls": self.stalls}


class GateWriter:
    """The recorder's end: ``confirm(k)`` from its writer thread, never blocking it."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)
        self.closed = False
        self.unsent = 0
        self._owed: int | None = None

    def confirm(self, tick: int) -> None:
        if self.closed:
            return
        try:
            if self._owed is not None:   # one the plant could not take before: it goes first
                os.write(self.fd, _TICK.pack(self._owed & 0xFFFFFFFF))
                self._owed = None
            os.write(self.fd, _TICK.pack(tick & 0xFFFFFFFF))
        except BlockingIOError:
            self.unsent += 1   # the pipe is full: the latest is written with the next confirmation
            self._owed = tick
        except OSError:
            self.closed = True  # the plant is gone

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                os.close(self.fd)
            except OSError:
                pass
