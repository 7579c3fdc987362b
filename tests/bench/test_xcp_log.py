"""/xcp/calibration in a log: replay applies it at its tick, and refuses one that is no change of the image.

The golden log (BM13, 40/10 throughout) with a /xcp/calibration channel added: a
change the recorded ECU never had must make the replay differ from its tick on,
and only from it; records a hostile or damaged log could hold end the replay
with one line and exit 2."""

from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import orjson
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from firmware_py.core.calibration import load_calibration
from firmware_py.xcp.image import Layout
from vehicle_sim.bench.logs.mcap_reader import LogError
from vehicle_sim.bench.logs.mcap_schema import CALIBRATION_SCHEMA, CALIBRATION_TOPIC
from vehicle_sim.bench.logs.replay import replay_lockstep

LAY = Layout(load_calibration())
ALPHA = LAY.by_name["BM13.alpha_nm"].address


def with_calibration(golden: Path, out: Path, records: list[bytes], keep_s: float | None = None) -> Path:
    """``golden``'s schemas, channels, messages (its first ``keep_s`` seconds) and metadata, plus
    ``records`` on /xcp/calibration."""
    with open(golden, "rb") as f, open(out, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start()
        schemas, channels = {}, {}
        last = 0
        t0 = None
        for schema, channel, msg in r.iter_messages():
            t0 = msg.log_time if t0 is None else t0
            if keep_s is not None and msg.log_time - t0 > keep_s * 1e9:
                break
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id],
                                                          dict(channel.metadata))
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            last = msg.log_time
        sid = w.register_schema("opener/CalibrationWrite", "jsonschema", orjson.dumps(CALIBRATION_SCHEMA))
        cid = w.register_channel(CALIBRATION_TOPIC, "json", sid)
        for i, rec in enumerate(records):
            w.add_message(cid, last, rec, last, i)
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        w.finish()
    return out


def rec(tick=0, address=ALPHA, value=20.0, data=None, **kw) -> bytes:
    d = {"tick": tick, "address": address, "symbol": "BM13.alpha_nm", "old": 40.0, "new": value,
         "data": data if data is not None else struct.pack("<d", value).hex()}
    d.update(kw)
    return orjson.dumps(d)


def test_a_logged_change_is_applied_at_its_tick_and_only_from_there(golden, tmp_path):
    base, _ = replay_lockstep(golden)
    assert base.ok
    cmp, info = replay_lockstep(with_calibration(golden, tmp_path / "a.mcap", [rec(tick=1000, value=5.0)]))
    assert info["calibration_writes"] == 1
    assert not cmp.ok and cmp.first.startswith("tick ")
    first = int(cmp.first.split()[1])
    assert first >= 1000                     # identical up to the change
    same, _ = replay_lockstep(with_calibration(golden, tmp_path / "b.mcap", [rec(tick=1000, value=40.0)]))
    assert same.ok                           # the recorded value again: nothing changes


@pytest.mark.parametrize("record, why", [
    (rec(address=0x100), "is not a calibration element"),
    (rec(address=ALPHA + 4), "is not a calibration element"),                 # the middle of a value
    (rec(data="00" * 4), "is not a calibration element"),                     # half a FLOAT64
    (rec(value=600.0), "outside [0, 500]"),
    (rec(data=struct.pack("<d", float("nan")).hex()), "outside [0, 500]"),
    (rec(address=LAY.by_name["split.traction.speed_rpm"].address, data="00" * 8), "read-only"),
    (rec(tick=-1), "is not a calibration change"),
    (rec(tick="1000"), "is not a calibration change"),
    (rec(data="zz" * 8), "is not a calibration change"),
    (rec(data="00" * 100), "is not a calibration change"),
    (b"{not json", "is not a calibration change"),
    (orjson.dumps({"tick": 3}), "is not a calibration change"),
    (orjson.dumps([1, 2]), "is not a calibration change"),
])
def test_a_record_that_is_no_change_of_the_image_is_refused_in_one_line(golden, tmp_path, record, why):
    log = with_calibration(golden, tmp_path / "bad.mcap", [record], keep_s=1.0)
    with pytest.raises(LogError, match=re.escape(why)):
        replay_lockstep(log)


@pytest.mark.parametrize("record", [rec(value=600.0), b"{not json"])
def test_opener_replay_says_it_in_one_line_and_exits_2(golden, tmp_path, record):
    log = with_calibration(golden, tmp_path / "bad.mcap", [record], keep_s=1.0)
    p = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "replay", str(log)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "/xcp/calibration" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr
