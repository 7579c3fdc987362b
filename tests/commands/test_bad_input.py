"""Every command with bad input: one line on stderr, a non-zero exit, never a traceback.

Each refusal runs the command in this process (``vehicle_sim.commands.main``, the
``opener`` fixture: stdout, stderr and exit status as a fresh interpreter shows them;
nothing is started before the input is checked). The corrupted log's replay runs as a
user would (a fresh interpreter). Files that are bad in a particular way are made per
test from the shipped ones.
"""

import os

import pytest

from dbc import DBC_PATH

NO_VCAN9 = not os.path.exists("/sys/class/net/vcan9")


@pytest.fixture(scope="module")
def bad(tmp_path_factory, golden):
    d = tmp_path_factory.mktemp("bad")
    files = {
        "dbc": d / "bad.dbc", "cal": d / "ecu.toml", "params": d / "params.toml", "cycle": d / "cycle.csv",
        "scenario": d / "scenario.toml", "junk": d / "junk.mcap", "empty": d / "empty.mcap", "afile": d / "afile",
    }
    files["dbc"].write_text(DBC_PATH.read_text().replace("BO_ 512 EM_TorqueCmd: 8 EM", "BO_ 512 EM_TorqueCmd: six EM"))
    files["cal"].write_text("[meta]\n")
    files["params"].write_text("[meta]\nname = 'x'\n")
    files["cycle"].write_text("time_s,speed_kmh\n0,0\n1,-3\n")
    files["scenario"].write_text("[[fault]]\nkind = 'melt'\n")
    files["junk"].write_bytes(b"not an mcap at all")
    files["empty"].write_bytes(b"")
    files["afile"].write_text("a file, not a directory\n")
    return {"golden": str(golden), **{k: str(v) for k, v in files.items()}}


VIRTUAL = ["-i", "virtual", "-c", "bad-input"]


@pytest.fixture(autouse=True)
def _a_node_of_this_process_on_the_virtual_bus():
    """Another bus of this process on VIRTUAL's channel: alone there, ``record`` (and a lock-step
    node) is refused before its own input is read (python-can's virtual bus reaches no other process)."""
    import can

    with can.Bus(interface="virtual", channel=VIRTUAL[-1]):
        yield

# (id, argv with {placeholders} for the bad files, fragments the error line must contain)
CASES = [
    # opener run: everything is checked before a process is started
    ("run unknown cycle", ["run", "--cycle", "nope"], ["unknown cycle 'nope'"]),
    ("run bad cycle file", ["run", "--cycle-file", "{cycle}"], ["{cycle}", "line 3"]),
    ("run unknown strategy", ["run", "--cycle", "nedc", "--strategy", "BM99"], ["unknown strategy 'BM99'"]),
    ("run malformed DBC", ["run", "--cycle", "nedc", "--dbc", "{dbc}"], ["{dbc}", "malformed DBC"]),
    ("run missing DBC", ["run", "--cycle", "nedc", "--dbc", "/nonexistent.dbc"], ["no such DBC file"]),
    ("run malformed calibration", ["run", "--cycle", "nedc", "--ecu-calibration", "{cal}"], ["{cal}", "missing section"]),
    ("run malformed parameters", ["run", "--cycle", "nedc", "--params", "{params}"], ["{params}", "missing"]),
    ("run bad fault", ["run", "--cycle", "nedc", "--fault", "drop:NO_SUCH_MSG@1"], ["NO_SUCH_MSG"]),
    ("run bad fault kind", ["run", "--cycle", "nedc", "--fault", "melt@1"], ["melt"]),
    ("run bad scenario", ["run", "--cycle", "nedc", "--scenario", "{scenario}"], ["{scenario}"]),
    ("run missing scenario", ["run", "--cycle", "nedc", "--scenario", "/nonexistent.toml"], ["/nonexistent.toml"]),
    # the ECU process
    ("ecu malformed DBC", ["ecu", "--dbc", "{dbc}", *VIRTUAL], ["malformed DBC"]),
    ("ecu malformed calibration", ["ecu", "--ecu-calibration", "{cal}", *VIRTUAL], ["{cal}", "missing section"]),
    ("ecu unknown strategy", ["ecu", "--strategy", "BM99", *VIRTUAL], ["unknown strategy 'BM99'"]),
    ("ecu bad fault", ["ecu", "--fault", "drop:NO_SUCH_MSG@1", *VIRTUAL], ["NO_SUCH_MSG"]),
    ("ecu unknown interface", ["ecu", "-i", "no_such_interface", "-c", "x"], ["no_such_interface"]),
    # the plant process
    ("sim unknown cycle", ["sim", "--cycle", "nope", *VIRTUAL], ["unknown cycle 'nope'"]),
    ("sim malformed DBC", ["sim", "--cycle", "nedc", "--dbc", "{dbc}", *VIRTUAL], ["malformed DBC"]),
    ("sim malformed parameters", ["sim", "--cycle", "nedc", "--params", "{params}", *VIRTUAL], ["{params}"]),
    ("sim bad fault", ["sim", "--cycle", "nedc", "--fault", "busdown@x", *VIRTUAL], ["busdown@x"]),
    # replay and record
    ("replay non-MCAP", ["replay", "{junk}"], ["{junk}", "not an MCAP file"]),
    ("replay empty file", ["replay", "{empty}"], ["{empty}", "empty"]),
    ("replay missing file", ["replay", "/nonexistent.mcap"], ["cannot read log"]),
    ("replay a directory", ["replay", "/tmp"], ["cannot read log"]),
    ("replay unknown strategy", ["replay", "{golden}", "--strategy", "BM99"], ["unknown strategy 'BM99'"]),
    ("replay malformed calibration", ["replay", "{golden}", "--ecu-calibration", "{cal}"], ["{cal}"]),
    ("record unwritable", ["record", *VIRTUAL, "{afile}/x.mcap", "--duration", "1"], ["is not a directory"]),
    # study
    ("study unknown cycle", ["study", "--cycles", "nope"], ["unknown cycle 'nope'"]),
    ("study unknown strategy", ["study", "--strategies", "BM99"], ["unknown strategy 'BM99'"]),
    ("study malformed calibration", ["study", "--ecu-calibration", "{cal}"], ["{cal}"]),
    ("study malformed parameters", ["study", "--params", "{params}"], ["{params}"]),
    ("study unwritable out", ["study", "--out", "{afile}/x"], ["cannot write to"]),
    # simulate
    ("simulate unknown cycle", ["simulate", "--cycle", "nope"], ["unknown cycle 'nope'"]),
    ("simulate unknown policy", ["simulate", "--cycle", "nedc", "--policy", "nope"], ["nope"]),
]
if NO_VCAN9:
    CASES += [
        ("run missing bus", ["run", "--cycle", "nedc", "-i", "socketcan", "-c", "vcan9"], ["vcan9"]),
        ("ecu missing bus", ["ecu", "-i", "socketcan", "-c", "vcan9"], ["vcan9"]),
        ("sim missing bus", ["sim", "--cycle", "nedc", "-i", "socketcan", "-c", "vcan9"], ["vcan9"]),
        ("record missing bus", ["record", "-i", "socketcan", "-c", "vcan9", "/tmp/x.mcap"], ["vcan9"]),
        ("replay onto a missing bus", ["replay", "{golden}", "--realtime", "-i", "socketcan", "-c", "vcan9"], ["vcan9"]),
    ]


@pytest.mark.parametrize("argv,fragments", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_non_zero(argv, fragments, bad, one_line_error, opener):
    argv = [a.format(**bad) for a in argv]
    p = opener(*argv, timeout=120)
    one_line_error(p, *[f.format(**bad) for f in fragments])


def test_a_missing_bus_says_how_to_create_it(opener):
    if not NO_VCAN9:
        pytest.skip("vcan9 exists here")
    p = opener("run", "--cycle", "nedc", "-i", "socketcan", "-c", "vcan9")
    assert "setup_vcan.sh" in p.stderr or "vcan_vm.sh" in p.stderr, p.stderr


def _inside_the_chunk_after(data: bytes, offset: int) -> int:
    """The middle of the first Chunk record (MCAP opcode 0x06) that ends after ``offset``:
    damage there hits recorded frames, not an index a streaming reader never reads."""
    pos = 8  # past the magic
    while pos + 9 <= len(data):
        op, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        end = pos + 9 + length
        if op == 0x06 and end > offset:
            return pos + 9 + length // 2
        pos = end
    raise AssertionError("the golden log has no chunk after the middle")


def test_replay_of_a_corrupted_log_uses_what_is_readable_and_says_where(tmp_path, golden, opener_process):
    """Damaged bytes mid-file (not a cut): everything before them is replayed, the damage is
    named, nothing is lost silently."""
    data = bytearray(golden.read_bytes())
    mid = _inside_the_chunk_after(data, len(data) // 2)
    for i in range(mid, mid + 64):
        data[i] ^= 0xA5
    f = tmp_path / "corrupt.mcap"
    f.write_bytes(bytes(data))
    p = opener_process("replay", str(f), timeout=300)
    assert "Traceback" not in p.stderr
    assert p.returncode == 0 and "identical" in p.stdout, p.stdout + p.stderr
    assert "damaged data there" in p.stdout and "truncated" in p.stderr
