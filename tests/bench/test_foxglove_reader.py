"""The field's own readers read our MCAP logs (vehicle_sim/bench/logs/mcap_writer.py).

- The Foxglove app's reader: ``@mcap/core``'s ``McapIndexedReader`` in node
  (tests/js/read_mcap.mjs), which reads every message through the summary, the chunk
  indexes and each chunk's message indexes. Before every index was written it threw
  "Encountered a chunk index without message indexes and non-zero start and end times"
  on our logs; a log written then (tests/data/log_without_message_indexes.mcap) still makes it throw.
- The Python ``mcap`` package's seeking reader (its indexed path), and every message
  checked against its channel's JSON schema with ``jsonschema``; /rig/events also against
  Foxglove's own published foxglove.Log schema (``@foxglove/schemas``).

Needs ``node``: skipped without it. tests/js/node_modules is installed here
(``npm ci``, from the committed package-lock.json) where it is missing.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import time
from pathlib import Path

import orjson
import pytest

from vehicle_sim.bench.logs.mcap_reader import ReadReport, iter_messages
from vehicle_sim.bench.logs.mcap_schema import EVENT_TOPIC

JS = Path(__file__).resolve().parents[1] / "js"
NPM_CI_TIMEOUT_S = 600
TICK_NS = 10_000_000
OLD_ERROR = "Encountered a chunk index without message indexes and non-zero start and end times"


@pytest.fixture(scope="session")
def node() -> str:
    """node, with tests/js's packages installed (npm ci where node_modules is missing)."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not on PATH: the Foxglove reader (@mcap/core) runs in node")
    # npm writes node_modules/.package-lock.json when an install has finished; older than
    # package-lock.json: installed before the pins changed
    done = JS / "node_modules" / ".package-lock.json"
    if not done.is_file() or done.stat().st_mtime < (JS / "package-lock.json").stat().st_mtime:
        npm = shutil.which("npm")
        if npm is None:
            pytest.fail("node is on PATH but npm is not: cannot install tests/js's packages (npm ci)")
        try:
            p = subprocess.run([npm, "ci", "--prefix", str(JS), "--no-audit", "--no-fund"],
                               capture_output=True, text=True, timeout=NPM_CI_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            shutil.rmtree(JS / "node_modules", ignore_errors=True)
            pytest.fail(f"npm ci --prefix {JS} did not finish in {NPM_CI_TIMEOUT_S} s")
        if p.returncode != 0:
            shutil.rmtree(JS / "node_modules", ignore_errors=True)   # no half install for the next run
            pytest.fail(f"npm ci --prefix {JS} failed ({p.returncode}):\n{p.stderr}{p.stdout}")
    return node


def foxglove_read(node: str, path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([node, str(JS / "read_mcap.mjs"), str(path)], capture_output=True, text=True, timeout=300)


def foxglove(node: str, path: Path) -> dict:
    """What Foxglove's indexed reader read from ``path`` (read_mcap.mjs's JSON); fails if it threw."""
    p = foxglove_read(node, path)
    assert p.returncode == 0, f"@mcap/core's McapIndexedReader on {path}: {p.stderr}"
    return json.loads(p.stdout)


def our_topics(path: Path) -> dict[str, int]:
    rr = ReadReport()
    list(iter_messages(path, report=rr))
    assert not rr.truncated, rr.where
    return dict(rr.topics)


def _run_log(opener_process, path: Path, *args: str) -> tuple[Path, int, int]:
    """``opener run ... --log path`` as a user runs it; (path, wall-clock ns before, after)."""
    before = time.time_ns()
    p = opener_process("run", "--no-reference", "--cycle", "NEDC", *args, "--embedded", "--log", str(path), timeout=300)
    after = time.time_ns()
    assert p.returncode == 0, p.stdout + p.stderr
    return path, before, after


@pytest.fixture(scope="module")
def fresh(tmp_path_factory, opener_process) -> Path:
    """A lock-step log written today: 20 s of NEDC."""
    return _run_log(opener_process, tmp_path_factory.mktemp("fox") / "fresh.mcap", "--duration", "20")[0]


@pytest.fixture(scope="module")
def fresh_fox(node, fresh) -> dict:
    return foxglove(node, fresh)


@pytest.fixture(scope="module")
def fresh_ours(fresh) -> dict[str, int]:
    return our_topics(fresh)


# -- the Foxglove app's reader ------------------------------------------------------


def test_foxglove_reads_every_message_through_the_index(fresh_fox, fresh_ours):
    fox = fresh_fox
    assert fox["topics"] == fresh_ours
    assert fox["messages"] == sum(fresh_ours.values()) == int(fox["statistics"]["message_count"])
    assert fox["chunk_indexes"] > 1
    assert all(fox["chunk_indexes_with_message_indexes"]), fox["chunk_indexes_with_message_indexes"]
    # simulated time: 20 s driven is 20 s of log time (the first and last tick's both ends: one tick more)
    span = int(fox["last_log_time"]) - int(fox["first_log_time"])
    assert abs(span - 20_000_000_000) <= 2 * TICK_NS, span
    assert (fox["statistics"]["message_start_time"], fox["statistics"]["message_end_time"]) == \
        (fox["first_log_time"], fox["last_log_time"])


def test_foxglove_sees_the_attachments_metadata_and_schemas(fresh_fox, root):
    import vehicle_sim

    fox = fresh_fox
    dbc_sha = hashlib.sha256((root / "dbc" / "opener.dbc").read_bytes()).hexdigest()
    by_name = {a["name"]: a for a in fox["attachments"]}
    assert sorted(by_name) == sorted(fox["attachment_indexes"])
    dbc = [a for n, a in by_name.items() if n.endswith("opener.dbc")]
    assert len(dbc) == 1 and dbc[0]["sha256"] == dbc_sha
    cal = [a for n, a in by_name.items() if n.startswith("ecu_calibration/")]
    assert len(cal) == 1, sorted(by_name)

    meta = fox["metadata"]
    assert fox["metadata_indexes"] == ["opener", "opener.recording"]   # (the recorder's account, at close)
    assert meta["log_format"] == "2"
    assert meta["version"] == vehicle_sim.__version__
    assert meta["mode"] == "lockstep"
    assert meta["strategy"] == "BM13"
    assert meta["dbc_sha256"] == dbc_sha
    assert meta["ecu_calibration_sha256"] == cal[0]["sha256"]

    assert set(fox["channels"]) == set(fox["topics"])
    for topic, ch in fox["channels"].items():
        assert (ch["message_encoding"], ch["schema_encoding"]) == ("json", "jsonschema"), topic
        assert ch["schema_name"], topic
    assert fox["channels"][EVENT_TOPIC]["schema_name"] == "foxglove.Log"
    assert fox["channels"]["/can/raw"]["schema_name"] == "opener/CanFrames"
    assert fox["channels"]["/can/EM_Status"]["schema_name"] == "EM_Status"


def test_an_old_log_throws_in_foxglove_but_our_readers_read_it(node, root, fresh_fox):
    """tests/data/log_without_message_indexes.mcap (the golden log until the frames were authenticated)
    was written before every index was (chunk indexes only). Foxglove's
    indexed reader throws on it, run by hand and here: "Encountered a chunk index without
    message indexes and non-zero start and end times" (exit 1, nothing read) - while it
    reads the fresh log (fresh_fox): the message indexes are the fix. Our reader and the
    Python mcap reader (which needs only the chunk indexes) read all of it."""
    from mcap.reader import make_reader

    golden = root / "tests" / "data" / "log_without_message_indexes.mcap"

    p = foxglove_read(node, golden)
    assert p.returncode != 0 and OLD_ERROR in p.stderr, (p.returncode, p.stderr)
    assert p.stdout == ""

    ours = our_topics(golden)
    with open(golden, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert not any(c.message_index_offsets for c in summary.chunk_indexes)   # the old format
        theirs: dict[str, int] = {}
        for _, channel, _ in reader.iter_messages(log_time_order=True):
            theirs[channel.topic] = theirs.get(channel.topic, 0) + 1
    assert ours == theirs
    assert sum(ours.values()) == summary.statistics.message_count


def test_foxglove_reads_both_formats_of_one_drive_with_the_same_decoded_counts(node, tmp_path, opener_process):
    """The same 10 s lock-step drive recorded in format 1 (a message a frame) and format 2 (a tick's
    frames a message): Foxglove's indexed reader reads both whole, the decoded channels with the
    same counts; /can/raw holds the same frames in about a tenth of the messages."""
    import os

    from vehicle_sim.bench.logs.mcap_reader import iter_frames

    old = _run_log(lambda *a, **kw: opener_process(*a, env={**os.environ, "OPENER_LOG_LAYOUT": "frame"}, **kw),
                   tmp_path / "f1.mcap", "--duration", "10")[0]
    new = _run_log(opener_process, tmp_path / "f2.mcap", "--duration", "10")[0]
    a, b = foxglove(node, old), foxglove(node, new)
    assert a["topics"] == our_topics(old) and b["topics"] == our_topics(new)
    decoded = lambda fox: {t: n for t, n in fox["topics"].items() if t != "/can/raw"}  # noqa: E731
    assert decoded(a) == decoded(b) and len(decoded(b)) > 10
    frames = sum(1 for _ in iter_frames(new))
    assert frames == sum(1 for _ in iter_frames(old)) == a["topics"]["/can/raw"]
    assert b["topics"]["/can/raw"] * 5 < frames
    assert a["channels"]["/can/raw"]["schema_name"] == "can_msgs/Frame"


# -- the Python mcap package's indexed path ------------------------------------------


def test_python_mcap_seeking_reader_and_every_message_against_its_schema(fresh, fresh_ours, node):
    import jsonschema
    from mcap.reader import SeekingReader, make_reader

    foxglove_log = json.loads(subprocess.run([node, str(JS / "foxglove_schema.mjs"), "Log"], capture_output=True,
                                             text=True, timeout=60, check=True).stdout)
    fox_log = jsonschema.Draft202012Validator(foxglove_log)   # Foxglove's own foxglove.Log (@foxglove/schemas)
    validators: dict[int, jsonschema.protocols.Validator] = {}
    counts: dict[str, int] = {}
    last_t = 0
    events = []
    with open(fresh, "rb") as f:
        reader = make_reader(f)
        # make_reader on a seekable file is a SeekingReader, whose iter_messages (mcap 1.6,
        # site-packages/mcap/reader.py) reads the footer's summary (get_summary), takes the
        # chunk indexes from it (_chunks_matching_topics), seeks to each chunk_start_offset
        # and reads the chunks in log-time order through a heap of chunk indexes; it falls
        # back to a linear NonSeekingReader only where the summary has no chunk indexes. (It
        # decompresses whole chunks: the message indexes are what @mcap/core needs.)
        assert isinstance(reader, SeekingReader)
        summary = reader.get_summary()
        assert summary is not None and len(summary.chunk_indexes) > 1
        stats = summary.statistics
        assert abs(stats.message_end_time - stats.message_start_time - 20_000_000_000) <= 2 * TICK_NS
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert message.log_time >= last_t   # the index's log-time order
            last_t = message.log_time
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            v = validators.get(channel.id)
            if v is None:
                assert schema is not None and schema.encoding == "jsonschema", channel.topic
                s = json.loads(schema.data)
                cls = jsonschema.validators.validator_for(s)
                cls.check_schema(s)
                v = validators[channel.id] = cls(s)
            rec = orjson.loads(message.data)
            v.validate(rec)
            if channel.topic == EVENT_TOPIC:
                fox_log.validate(rec)
                events.append(rec)
    assert counts == fresh_ours
    assert stats.message_count == sum(counts.values())
    assert len(events) >= 2
    for e in events:   # foxglove.Log: level, message, timestamp (Foxglove's Log panel)
        assert e["level"] in range(6) and isinstance(e["message"], str) and e["message"]
        assert set(e["timestamp"]) == {"sec", "nsec"} and 0 <= e["timestamp"]["nsec"] < 1_000_000_000


def test_decoded_channels_hold_value_table_names(fresh):
    from dbc.codec import default_codec

    sig = next(s for s in default_codec().by_name["EM_Status"].signals if s.name == "ecu_mode")
    table = {int(k): str(v) for k, v in sig.choices.items()}   # the DBC's value table
    seen = set()
    for _, _, data in iter_messages(fresh, {"/can/EM_Status"}):
        rec = orjson.loads(data)
        assert isinstance(rec["ecu_mode"], str) and isinstance(rec["ecu_mode_value"], (int, float))
        assert rec["ecu_mode"] == table[int(rec["ecu_mode_value"])]
        seen.add(rec["ecu_mode"])
    assert "normal" in seen


# -- a real-time log ----------------------------------------------------------------


def test_foxglove_reads_a_realtime_log_whose_times_are_receive_times(node, tmp_path, opener_process):
    path, before, after = _run_log(opener_process, tmp_path / "rt.mcap", "--duration", "5", "--mode", "realtime")
    fox = foxglove(node, path)
    assert fox["topics"] == our_topics(path)
    assert all(fox["chunk_indexes_with_message_indexes"])
    assert fox["metadata"]["mode"] == "realtime"
    first, last = int(fox["first_log_time"]), int(fox["last_log_time"])
    # receive times: inside the run's wall-clock time, about as long as the run (5 s driven at
    # real pace, plus start and end), not simulated time
    assert before <= first < last <= after, (before, first, last, after)
    assert last - first >= 4_000_000_000
