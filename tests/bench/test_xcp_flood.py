"""A third node floods the running ECU with SHORT_UPLOAD at 2 kHz over udp_multicast (the measured
attack: DEGRADED for 82-521 of 1490 ticks with input timeouts before the command budget). Now the
flood gets one ERR_CMD_BUSY and then silence: the ECU stays NORMAL with no input timeout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import orjson
import pytest

from tests.netns import NETNS, NETNS_WHY, netns_ok

ROOT = Path(__file__).resolve().parents[2]
FLOODER = r'''
import struct, sys, time, can
bus = can.Bus(interface="udp_multicast", channel="239.74.163.2")
end = time.monotonic() + float(sys.argv[1])
busy = answered = sent = 0
def frame(b):
    return can.Message(arbitration_id=0x7F0, data=bytes(b).ljust(8, b"\0"), is_extended_id=False)
t = time.monotonic()
while time.monotonic() < end:
    bus.send(frame([0xFF, 0]) if sent % 100 == 0 else frame([0xF4, 4, 0, 0, *struct.pack("<I", 0x80004)]))
    sent += 1
    t += 0.0005                                   # 2 kHz
    while True:
        m = bus.recv(max(0.0, t - time.monotonic()))
        if m is None:
            break
        if m.arbitration_id == 0x7F1:
            answered += 1
            busy += m.data[0] == 0xFE and m.data[1] == 0x10
print(f"{sent} {answered} {busy}")
'''


@pytest.mark.slow
@pytest.mark.skipif(not netns_ok(), reason=NETNS_WHY)
def test_a_2khz_short_upload_flood_from_a_third_node_leaves_the_ecu_normal(tmp_path):
    (tmp_path / "flood.py").write_text(FLOODER)
    log = tmp_path / "flood.mcap"
    script = (f"{sys.executable} -m vehicle_sim.commands run --mode realtime --xcp --no-reference --cycle ftp75 "
              f"--duration 15 -i udp_multicast -c 239.74.163.2 --log {log} --json > {tmp_path}/run.json & "
              f"sleep 4; {sys.executable} {tmp_path}/flood.py 10; wait")
    p = subprocess.run(["unshare", "-n", "sh", "-c", NETNS, "netns", "sh", "-c", script], capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    sent, answered, busy = map(int, p.stdout.split()[-3:])
    assert sent > 10_000 and busy >= 1 and answered < sent / 4     # most of the flood gets no frame back
    rep = json.loads((tmp_path / "run.json").read_text())
    # One timeout of each input at most: the run's end, when the plant has stopped and the ECU's clock has
    # not (an attack-free run has the same); the flood's were many, and DEGRADED.
    assert all(reasons.get("timeout", 0) <= 1 for reasons in rep.get("ecu_rejected", {}).values()), rep.get("ecu_rejected")
    from vehicle_sim.bench.logs.mcap_reader import iter_messages

    states = [orjson.loads(d) for _, _, d in iter_messages(log, {"/ecu/state"})]
    modes = [st["ecu_mode"] for st in states]
    normal = [i for i, m in enumerate(modes) if m == 1]
    # NORMAL throughout; else the first record that is not, with the ECU's report, says why
    left = next((st for st in states[normal[0]:] if st["ecu_mode"] != 1), None) if normal else None
    assert len(modes) > 1000 and normal and left is None, (sorted(set(modes)), left, rep.get("ecu_overruns"),
                                                           rep.get("ecu_rejected"), rep.get("ecu_secoc"))
    print(f"flood: {sent} commands, {answered} answers ({busy} busy); ECU overruns {rep.get('ecu_overruns')}")
