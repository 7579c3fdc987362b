"""The real-time loop's reading of frames, on a simulated clock.

A frame is stamped with the tick the ECU reads it in. The loop used to read
until the queue was empty before it stepped: an ECU that reads more slowly
than frames come (seen in the emulated guest: 4-8 ms a frame) stayed in that
loop for seconds, stamped everything with the tick it had started in, then
skipped the missed ticks - and its supervision saw every input silent for as
long as the loop had read, although frames had come all the time."""

import types

import can
import pytest

from dbc.codec import default_codec
from firmware_py import runtime as rtmod
from firmware_py.core.calibration import load_calibration
from firmware_py.core.energy_manager import EnergyManager
from firmware_py.core.signals import EcuMode
from vehicle_sim.bench.logs.mcap_reader import iter_frames


class SlowReader:
    """A bus whose frames arrive at their recorded times on a simulated clock; every frame
    read costs ``read_s`` of that clock (an ECU slower at reading than the bus is at sending)."""

    def __init__(self, frames, clock, read_s):
        self.frames, self.clock, self.read_s, self.i = frames, clock, read_s, 0

    def recv(self, timeout=None):
        if self.i < len(self.frames) and self.frames[self.i][0] <= self.clock[0]:
            _, fid, data = self.frames[self.i]
            self.i += 1
            self.clock[0] += self.read_s
            return can.Message(arbitration_id=fid, data=data, is_extended_id=False)
        return None

    def send(self, msg, timeout=None):
        pass

    def shutdown(self):
        pass


def recorded_secoc(golden):
    """An ECU-side SecOC in the freshness session the golden run's ECU had (its handshake frames)."""
    from dbc.bus.keys import load_keys
    from dbc.secoc import SecOC
    from dbc.secoc_log import LogSessions

    codec = default_codec()
    secoc = SecOC(codec, load_keys(), "ecu")
    follow = LogSessions(secoc)
    for _, fid, data, _ in iter_frames(golden):
        if codec.by_id.get(fid) is not None and codec.by_id[fid].handshake:
            follow.on_frame(fid, bytes(data))
    assert secoc.session is not None
    return secoc


@pytest.fixture
def plant_frames(golden):
    """The plant's input frames of the golden (lock-step) run, valid CRCs and counters, each
    tick's at tick x 10 ms as a real-time plant sends them."""
    from dbc.lockstep import read_sync

    codec = default_codec()
    sync = codec["SIM_Sync"].frame_id
    inputs = {m.frame_id for m in codec.messages if "EM" not in m.senders}
    out, pending = [], []
    for _, fid, data, _ in iter_frames(golden):
        if fid == sync:
            got = read_sync(codec, bytes(data))
            if got is not None and got[0] < 60000:
                out += [(got[0] * 0.01 + 1e-5 * i, f, d) for i, (f, d) in enumerate(pending)]
            pending = []
        elif fid in inputs:
            pending.append((fid, bytes(data)))
    return out


def run_on_simulated_clock(monkeypatch, frames, read_s, duration_s, late=None, secoc=None):
    """``late``: (deadline s, by s) - the one wake-up that comes late (the process was not run)."""
    clock = [0.0]
    fake_time = types.SimpleNamespace(monotonic=lambda: clock[0], perf_counter=lambda: clock[0])
    monkeypatch.setattr(rtmod, "time", fake_time)

    def sleep_until(deadline):
        clock[0] = max(clock[0], deadline)
        if late is not None and abs(deadline - late[0]) < 1e-6:
            clock[0] += late[1]
        return clock[0]

    monkeypatch.setattr(rtmod, "sleep_until", sleep_until)
    modes = []
    rt = rtmod.EcuRuntime(EnergyManager(load_calibration(), "BM13"), default_codec(), SlowReader(frames, clock, read_s),
                          state_sink=lambda snap: modes.append(snap.outputs.ecu_mode), secoc=secoc)
    s = rt.run_realtime(duration_s, rt=False)
    return s, modes


def test_an_ecu_that_reads_slower_than_frames_come_still_steps_and_sees_them(monkeypatch, plant_frames, golden):
    frames = [f for f in plant_frames if f[0] < 5.0]   # frames for all of the 2 s run and beyond
    per_tick = sum(1 for t, _, _ in frames if t < 1.0) / 100
    read_s = 0.012 / per_tick                         # reading takes 1.2 periods' worth of frames
    s, modes = run_on_simulated_clock(monkeypatch, frames, read_s, 2.0, secoc=recorded_secoc(golden))
    assert s.steps == 200
    assert EcuMode.SAFE_STOP not in modes, f"SAFE_STOP at step {modes.index(EcuMode.SAFE_STOP)}"
    assert EcuMode.NORMAL in modes
    # the steps kept the 10 ms period: reading took at most half of it
    assert s.overruns <= 2


def test_a_healthy_ecu_reads_every_frame_of_its_tick(monkeypatch, plant_frames, golden):
    frames = [f for f in plant_frames if f[0] < 3.0]
    s, modes = run_on_simulated_clock(monkeypatch, frames, 20e-6, 2.0, secoc=recorded_secoc(golden))
    assert s.steps == 200 and s.overruns == 0
    # everything sent before the last tick's read (at 2.04 s: the loop starts at 0.05 s)
    assert sum(1 for t, _, _ in frames if t < 2.03) <= s.rx_frames <= sum(1 for t, _, _ in frames if t < 2.05)
    assert set(modes[20:]) == {EcuMode.NORMAL}


def test_a_late_wake_up_steps_in_the_tick_it_is_and_stamps_its_frames_so(monkeypatch, plant_frames, golden):
    """Woken 70 ms late (at 1.02 s for the 0.95 s deadline), the loop used to read the frames
    there as the 0.95 s tick's and only then skip: a 60 ms gap on the bus right after
    looked 120 ms long to the supervision - failed, SAFE_STOP. It is a gap: missing, DEGRADED."""
    frames = [f for f in plant_frames if f[0] < 3.0 and not 1.015 < f[0] < 1.065]
    s, modes = run_on_simulated_clock(monkeypatch, frames, 20e-6, 2.0, late=(0.95, 0.07),
                                     secoc=recorded_secoc(golden))
    assert s.steps == 200 and s.overruns == 7
    assert EcuMode.SAFE_STOP not in modes, f"SAFE_STOP at step {modes.index(EcuMode.SAFE_STOP)}"
    assert EcuMode.DEGRADED in modes
