"""Fixed-rate scheduling helpers shared by the rig's processes (the ECU's and the plant's shells).

Deadlines are absolute (next = start + k x period): sleep until 1 ms before,
then spin, which keeps wake-up lateness p99 near 15 µs on an idle machine
where plain sleep gives ~0.8 ms (docs/rig.md, measured facts).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import time

SPIN_S = 0.001


def realtime_setup(enable: bool = True, priority: int = 10) -> str:
    """SCHED_FIFO and memory locking where the system allows; says what it got."""
    if not enable:
        return "real-time scheduling not requested"
    notes = []
    try:
        # SCHED_RESET_ON_FORK: no process this one starts inherits the real-time policy (a child busy
        # loop at the same FIFO priority would never yield a CPU); where the flag is unknown, without it.
        os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(priority))
        notes.append(f"SCHED_FIFO priority {priority}")
    except (PermissionError, OSError, AttributeError) as exc:
        notes.append(f"SCHED_FIFO not permitted ({getattr(exc, 'strerror', None) or exc}); normal scheduling")
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(3) == 0:  # MCL_CURRENT | MCL_FUTURE
            notes.append("memory locked")
        else:
            notes.append(f"mlockall not permitted ({os.strerror(ctypes.get_errno())})")
    except OSError as exc:
        notes.append(f"mlockall unavailable ({exc})")
    return "; ".join(notes)


def sleep_until(deadline: float) -> float:
    """Wait until time.monotonic() >= deadline (sleep, then spin the last ms); returns the wake time."""
    while True:
        now = time.monotonic()
        rest = deadline - now
        if rest <= 0.0:
            return now
        if rest > SPIN_S:
            time.sleep(rest - SPIN_S)


class quiet_interpreter:  # noqa: N801 - a context manager read as a statement: with quiet_interpreter():
    """What a 10 ms Python loop needs from the interpreter: a short GIL switch
    interval (a helper thread holding the GIL for the default 5 ms would delay
    the control thread by that much), and no cyclic garbage collection during the
    loop (the step allocates no cycles; refcounting frees everything)."""

    def __enter__(self):
        self._interval = sys.getswitchinterval()
        self._gc = gc.isenabled()
        sys.setswitchinterval(0.0002)
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def __exit__(self, *exc):
        sys.setswitchinterval(self._interval)
        gc.unfreeze()
        if self._gc:
            gc.enable()
        return False
