"""The progress bar of the long commands (``run``, ``simulate``, ``replay``, ``track``, ``analyze``).

The bench knows nothing of it: a command makes a bar and hands the bench its plain
callback ``on_progress(t_sim_s, total_s=None)`` (the simulated seconds driven so far;
the total where the bench learns it only as it goes, e.g. a log's length). The bar
goes to stderr, never stdout (``--json``'s line stays the last line of stdout), and
only where stderr is a terminal; ``--no-progress`` turns it off.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator

from tqdm import tqdm

REFRESH_S = 0.1  # at most ten redraws a second: the callback costs a clock read between them

# "nedc BM13:  42%|████      | 497/1180 s of the cycle [00:09<00:13, 53x real time]"
_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s{unit} [{elapsed}<{remaining}{postfix}]"
_FORMAT_OPEN = "{desc}: {n:.0f} s{unit} [{elapsed}{postfix}]"  # no total known (a course: its end decides)


def _width() -> dict:
    """tqdm's size: the terminal's as it changes, or where the terminal says it has no size (a
    pty nobody sized: `script`, some CI runners; tqdm then hides every bar) $COLUMNS x $LINES,
    else 80 x 24."""
    try:
        size = os.get_terminal_size(sys.stderr.fileno())
        if size.columns > 0 and size.lines > 0:
            return {"dynamic_ncols": True}
    except (OSError, ValueError):
        pass

    def env(name: str, default: int) -> int:
        try:
            n = int(os.environ.get(name, ""))
        except ValueError:
            return default
        return n if n > 0 else default
    return {"ncols": env("COLUMNS", 80), "nrows": env("LINES", 24)}


def add_progress_arg(p) -> None:
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (there is none anyway where stderr is not a terminal)")


def wanted(args) -> bool:
    """A bar: asked for (not --no-progress) and somewhere to see it (stderr a terminal)."""
    return not getattr(args, "no_progress", False) and sys.stderr.isatty()


MIN_BAR = 10   # columns the bar itself keeps; the words give way first (see Bar._fit)


def _columns(bar: tqdm) -> int:
    if bar.ncols:
        return int(bar.ncols)
    try:
        return os.get_terminal_size(sys.stderr.fileno()).columns or 80
    except (OSError, ValueError):
        return 80


class Bar:
    """One bar of simulated seconds: done, x real time, time left.

    Its line never wraps or loses its end: where the terminal is too narrow for every word and a
    bar of MIN_BAR, "x real time" becomes "x", then "s of the cycle" becomes "s", then the
    description is cut in its middle (tqdm itself would drop the bar and cut the line's end)."""

    def __init__(self, desc: str, total_s: float | None, unit: str = "of the cycle") -> None:
        self._first: tuple[float, float] | None = None  # (wall, simulated) time of the first progress
        self._next = 0.0
        self._desc, self._unit = desc, unit
        # delay: tqdm draws nothing before the first call (which fits the words first)
        self._bar = tqdm(total=total_s, desc=desc, unit=" " + unit, file=sys.stderr, leave=False, **_width(),
                         bar_format=_FORMAT if total_s else _FORMAT_OPEN, mininterval=REFRESH_S, delay=REFRESH_S)

    def _fit(self, rate: str) -> None:
        """The words for the terminal's width (rate: "5.8x real time")."""
        bar = self._bar
        cols = _columns(bar)
        short_rate = rate.removesuffix(" real time")
        for desc, unit, postfix in ((self._desc, self._unit, rate), (self._desc, self._unit, short_rate),
                                    (self._desc, "", short_rate), (None, "", short_rate)):
            bar.unit, bar.postfix = (" " + unit if unit else ""), postfix
            if desc is None:   # the description cut to what is left
                bar.desc = self._desc
                over = self._text_len(bar) + MIN_BAR - cols
                keep = max(4, len(self._desc) - over - 1)
                bar.desc = self._desc[:keep - keep // 2] + "…" + self._desc[len(self._desc) - keep // 2:]
                return
            bar.desc = desc
            if self._text_len(bar) + MIN_BAR <= cols:
                return

    @staticmethod
    def _text_len(bar: tqdm) -> int:
        d = bar.format_dict
        d["ncols"], d["bar_format"] = None, str(d["bar_format"]).replace("{bar}", "")
        return len(tqdm.format_meter(**d))

    def __call__(self, t_sim_s: float, total_s: float | None = None) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + REFRESH_S
        bar = self._bar
        if total_s and bar.total != total_s:
            bar.total = total_s
            bar.bar_format = _FORMAT
        bar.n = min(t_sim_s, bar.total) if bar.total else t_sim_s
        # x real time from the first simulated second on: the set-up before it (a process
        # starting, a log opening) is no part of the rate
        if self._first is None and t_sim_s > 0:
            self._first = (now, t_sim_s)
        rate = ""
        if self._first is not None and now > self._first[0]:
            x = (t_sim_s - self._first[1]) / (now - self._first[0])
            rate = f"{x:.1f}x real time" if x < 10 else f"{x:.0f}x real time"
        self._fit(rate)
        bar.refresh()

    def close(self) -> None:
        self._bar.close()


@contextlib.contextmanager
def bar(args, desc: str, total_s: float | None, unit: str = "of the cycle") -> Iterator[Bar | None]:
    """The bar, or None where none is wanted (the bench then skips the calls altogether)."""
    if not wanted(args):
        yield None
        return
    b = Bar(desc, total_s, unit)
    try:
        yield b
    finally:
        b.close()


class Later:
    """A bar drawn from its first call on (a run that comes after another, e.g. the BM5 reference)."""

    def __init__(self, args, desc: str, total_s: float | None, unit: str = "of the cycle", after=None) -> None:
        """``after``: the bar of the run before, closed as this one starts (one bar at a time: two
        stacked bars closing out of order left the cursor mid-line for the report)."""
        self._make: Callable[[], Bar] | None = (lambda: Bar(desc, total_s, unit)) if wanted(args) else None
        self._bar: Bar | None = None
        self.after = after

    @property
    def callback(self):
        return self if self._make is not None else None

    def __call__(self, t_sim_s: float, total_s: float | None = None) -> None:
        if self._bar is None:
            if self.after is not None:
                self.after.close()
            assert self._make is not None  # called only as ``callback``, which is None without a bar to make
            self._bar = self._make()
        self._bar(t_sim_s, total_s)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def counting(args, desc: str, total: int, unit: str) -> tqdm:
    """A bar of steps (logs read, phases of an optimisation) where there is no simulated time to
    show; redrawn twice a second by a thread of its own, so that its clock runs through a long step."""
    on = wanted(args)
    b = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, **(_width() if on else {}),
             disable=not on, mininterval=REFRESH_S)
    if not b.disable:
        def redraw() -> None:
            while not b.disable:  # tqdm.close sets it
                time.sleep(0.5)
                if not b.disable:
                    b.refresh()
        threading.Thread(target=redraw, name="progress", daemon=True).start()
    return b


def say_through(b: Bar | None, say: Callable[[str], None]) -> Callable[[str], None]:
    """``say`` as is without a bar; with one, the bar cleared for each line and drawn again after it."""
    if b is None:
        return say

    def said(line: str) -> None:
        with tqdm.external_write_mode(file=sys.stderr):
            say(line)
    return said
