"""How far a rig run has got, read off its recorder for a progress bar: no call on the
plant's or the ECU's path (in two processes there is none to make), a thread that looks
ten times a second."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator

from dbc.common.units import TICK_S

POLL_S = 0.1


def _sim_time(mlog, mode: str) -> Callable[[], float]:
    """Simulated seconds so far: lock-step, the last SIM_Sync tick the recorder saw; real time,
    the wall time since its first frame (the plant drives at one second a second)."""
    if mode == "lockstep":
        return lambda: (mlog._tick or 0) * TICK_S
    first: list[float] = []

    def since_first() -> float:
        if not first:
            if not mlog.frames:
                return 0.0
            first.append(time.monotonic())
        return time.monotonic() - first[0]
    return since_first


@contextlib.contextmanager
def watch(mlog, mode: str, on_progress: Callable[[float], None] | None) -> Iterator[None]:
    if on_progress is None:
        yield
        return
    now = _sim_time(mlog, mode)
    done = threading.Event()

    def look() -> None:
        while not done.wait(POLL_S):
            on_progress(now())

    th = threading.Thread(target=look, name="progress", daemon=True)
    th.start()
    try:
        yield
    finally:
        done.set()
        th.join(timeout=1)
