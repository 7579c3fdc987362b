"""scripts/xcp_session.py's A2L reader against hostile files: each one line, exit 2, in bounded time
and memory (RLIMIT_AS 1 GiB), no control byte echoed, nothing sent on a bus."""

from __future__ import annotations

import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def a2l(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("a2l") / "em.a2l"
    subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "a2l", str(p)], check=True, cwd=ROOT,
                   capture_output=True)
    return p


def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))


def session(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "scripts/xcp_session.py", "-i", "virtual", "-c", "a2l-reader", "--a2l",
                           str(path), "--connect-s", "0.5"], cwd=ROOT, capture_output=True, timeout=60,
                          preexec_fn=_limit)


def hostile(a2l: Path, d: Path) -> dict[str, tuple[Path, str]]:
    text = a2l.read_text()
    big = d / "big.a2l"
    big.write_text(text + ("/* padding */\n" * (6_100_000 // 14)))
    zero = d / "zero.a2l"
    zero.write_text(text.replace("/begin MODULE", '/include "/dev/zero"\n  /begin MODULE', 1))
    huge_inc = d / "inc.a2l"
    (d / "huge.txt").write_bytes(b" " * (1 << 20))   # (the cap refuses the /include, whatever it names)
    huge_inc.write_text(text.replace("/begin MODULE", '/include "huge.txt"\n  /begin MODULE', 1))
    self_inc = d / "self.a2l"
    self_inc.write_text(text.replace("/begin MODULE", '/include "self.a2l"\n  /begin MODULE', 1))
    garbage = d / "garbage.a2l"
    garbage.write_bytes(b"\x1b[2J\x1b]0;pwned\x07ASAP2_VERSION \x00\x9b31m" * 100)
    moved = d / "moved.a2l"
    i = text.index("/begin CHARACTERISTIC BM13.alpha_nm")
    j = text.index("0x", i)
    k = text.index(" ", j)
    moved.write_text(text[:j] + "0x1000300" + text[k:])   # the EPK kept, the address another value's
    return {"6 MB": (big, "more than 1 MiB"), "/include /dev/zero": (zero, "/include is refused"),
            "a large /include": (huge_inc, "/include is refused"), "self-include": (self_inc, "/include is refused"),
            "garbage": (garbage, "not an A2L of this ECU"), "moved address": (moved, "an edited A2L, refused")}


CASES = ("6 MB", "/include /dev/zero", "a large /include", "self-include", "garbage", "moved address")


@pytest.mark.parametrize("case", CASES)
def test_hostile_a2l_files_are_refused_in_one_line(a2l, tmp_path, case):
    path, why = hostile(a2l, tmp_path)[case]
    t0 = time.monotonic()
    r = session(path)
    dt = time.monotonic() - t0
    err = r.stderr.decode("ascii", "replace")
    assert r.returncode == 2, (case, err)
    assert len(err.strip().splitlines()) == 1 and why in err, (case, err)
    assert all(ch == "\n" or 0x20 <= ord(ch) < 0x7F for ch in err), (case, err)
    assert b"Traceback" not in r.stderr and r.stdout == b"", case
    assert dt < 30, (case, dt)   # mostly the interpreter's start: the refusal comes before any parse


def test_the_shipped_a2l_reads_in_seconds_not_minutes(a2l):
    """The 115 KB A2L opener writes, read cold (pya2ldb's one-time set-up of its SQLAlchemy model
    included), as the session does once per run. A 6.1 MB file took the parser 5 min 28 s before the
    size cap; this bounds the shipped file's read far below that, in CPU time, not wall time: one CI
    run on a machine shared with other jobs took 7 s of wall time, and the cold read costs 1.8-6.6 s
    of CPU here, depending on the day."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("xcp_session", ROOT / "scripts" / "xcp_session.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    t0 = time.process_time()
    epk, syms = mod.read_a2l(a2l)
    cpu = time.process_time() - t0
    assert cpu < 30.0, cpu
    assert epk.startswith("opener_em_") and "BM13.alpha_nm" in syms
    mod.cross_check(a2l, epk, syms)


def test_opener_a2l_takes_the_file_positionally_and_never_writes_through_a_link(tmp_path):
    target = tmp_path / "target"
    link = tmp_path / "lnk"
    link.symlink_to(target)
    r = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "a2l", "-o", str(link), "--overwrite"],
                       cwd=ROOT, capture_output=True)
    assert r.returncode == 2 and b"symbolic link" in r.stderr and not target.exists()
    r = subprocess.run([sys.executable, "-m", "vehicle_sim.commands", "a2l", str(tmp_path / "x.a2l")],
                       cwd=ROOT, capture_output=True)
    assert r.returncode == 0 and (tmp_path / "x.a2l").read_text().startswith("ASAP2_VERSION")
