"""The progress bar of the long commands (stderr only, only on a terminal, --no-progress) and the
run report's self-explaining lines (SOC start/end, ΔSOC_imp and its reference, the thesis's value,
min ΔT, the whole command's wall time)."""

import json
import os
import pty
import select
import subprocess
import sys

import pytest

from vehicle_sim.bench.offline.ecu_adapter import ecu_factory
from vehicle_sim.bench.offline.simulate import add_thesis, simulate
from vehicle_sim.driving.cycles import get_cycle
from vehicle_sim.loop.metrics import improvement_pct
from vehicle_sim.loop.report import format_report
from vehicle_sim.plant.model import PlantOptions

BAR = "s of the cycle"  # the bar's unit: in every frame tqdm draws


def _with_pty_stderr(root, *args, timeout=120, columns=120):
    """The command in a fresh interpreter, its stderr a terminal (a pty), its stdout a pipe:
    (return code, stdout, what the terminal got)."""
    master, slave = pty.openpty()
    env = dict(os.environ, COLUMNS=str(columns))
    p = subprocess.Popen([sys.executable, "-m", "vehicle_sim.commands", *args], cwd=root, env=env,
                         stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    got = b""
    try:
        while True:
            r, _, _ = select.select([master], [], [], timeout)
            if not r:
                raise AssertionError(f"no output for {timeout} s")
            try:
                chunk = os.read(master, 4096)
            except OSError:  # EIO: the child closed its end
                break
            if not chunk:
                break
            got += chunk
        out = p.stdout.read().decode()
        p.wait(timeout=timeout)
    finally:
        os.close(master)
        if p.poll() is None:
            p.kill()
    return p.returncode, out, got.decode(errors="replace")


def test_the_bar_is_drawn_on_a_terminal_stderr_and_never_on_stdout(root):
    code, out, term = _with_pty_stderr(root, "simulate", "--cycle", "nedc", "--duration", "60", "--strategy",
                                       "BM13", "--json")
    assert code == 0, term
    assert BAR in term and "%|" in term and "nedc BM13" in term
    assert "BM5 reference" in term  # the reference run has its bar too
    assert BAR not in out and "%|" not in out
    assert json.loads(out.strip().splitlines()[-1])["strategy"] == "BM13"  # --json's line stays the last


def test_no_progress_turns_it_off_on_a_terminal(root):
    code, out, term = _with_pty_stderr(root, "simulate", "--cycle", "nedc", "--duration", "20", "--no-reference",
                                       "--no-progress")
    assert code == 0, term
    assert BAR not in term and "%|" not in term
    assert "ΔSOC" in out


def test_the_rig_draws_its_bar_too(root, tmp_path):
    code, out, term = _with_pty_stderr(root, "run", "--cycle", "nedc", "--duration", "5", "--embedded",
                                       "--no-reference", "--log", tmp_path / "p.mcap")
    assert code == 0, term
    assert "nedc BM13 lockstep" in term and BAR in term
    assert BAR not in out and "log:" in out


@pytest.mark.parametrize("columns", [80, 60])
def test_the_bar_fits_its_terminal_and_keeps_its_end(root, tmp_path, columns):
    """Each frame the terminal gets fits its width, ends with the bracket that closes the times,
    and keeps a bar: where words do not fit, the rate's words, the unit, then the description
    give way (at 80 columns, "nedc BM13 lockstep ... 5.8x real tim" once lost its end)."""
    import re

    code, _out, term = _with_pty_stderr(root, "run", "--cycle", "nedc", "--duration", "5", "--embedded",
                                       "--no-reference", "--log", tmp_path / "p.mcap", columns=columns)
    assert code == 0, term
    frames = [re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", f).strip() for f in re.split(r"[\r\n]", term)]
    frames = [f for f in frames if "%|" in f]
    assert frames, term
    for f in frames:
        assert len(f) <= columns and f.endswith("]") and re.search(r"%\|.{8,}\| ", f), (columns, f)
    if columns == 80:
        assert any("nedc BM13 lockstep" in f for f in frames), frames


def test_no_bar_where_stderr_is_no_terminal(opener_process):
    p = opener_process("simulate", "--cycle", "nedc", "--duration", "20", "--strategy", "BM13", "--json")
    assert p.returncode == 0, p.stderr
    assert BAR not in p.stderr and "%|" not in p.stderr
    obj = json.loads(p.stdout.strip().splitlines()[-1])
    # the new keys, beside the old ones
    assert abs(obj["soc_start_pct"] - obj["soc_end_pct"] - obj["dsoc_pct"]) < 1e-9
    assert obj["dsoc_imp_pct"] == pytest.approx(improvement_pct(obj["dsoc_pct"], obj["reference_dsoc_pct"]))
    # the whole command's wall time holds the run and its reference
    assert obj["wall_total_s"] >= obj["wall_s"] + obj["reference_wall_s"]


@pytest.fixture(scope="module")
def cal():
    from firmware_py.core.calibration import load_calibration

    return load_calibration()


def test_the_report_explains_itself(params, cal):
    nedc = get_cycle("nedc").truncated(5)
    out = simulate(nedc, params, PlantOptions(), ecu_factory(cal, "BM13"), "BM13", label_key="strategy",
                   make_reference=ecu_factory(cal, "BM5"))
    m = out.report
    m["strategy_why"] = "default: the calibration's strategy.active"
    text = format_report(m, nedc, "strategy")
    assert "strategy BM13 (default: the calibration's strategy.active)" in text
    assert f"{m['soc_start_pct']:.2f} % at the start, {m['soc_end_pct']:.2f} % at the end" in text
    assert "relative: (ΔSOC_BM5 - ΔSOC) / ΔSOC_BM5" in text and "BM5's ΔSOC" in text
    assert m["switches"] < 2 and "no min ΔT: fewer than two switches" in text  # 5 s of NEDC: the car stands
    assert "wall time" in text and "in all" in text and "the BM5 reference" in text
    # a part of a cycle: no thesis value (the thesis's are the whole cycle's)
    add_thesis(m, "nedc", "BM13", True, whole=False)
    assert "thesis" not in m
    # the whole cycle (values as appendix B prints them; NEDC has no synchronised-clutch row)
    add_thesis(m, "nedc", "BM13", True, whole=True)
    text = format_report(m, nedc, "strategy")
    line = next(x for x in text.splitlines() if x.strip().startswith("thesis"))
    assert line.startswith("  thesis, appendix B ") and "(NEDC, ideal clutch)" in line
    assert "ΔSOC 3.950 %" in line and "+6.43 %" in line
    assert "min ΔT 25.9 s" in line


def test_run_reports_its_reference(opener, tmp_path, params, cal):
    p = opener("run", "--cycle", "nedc", "--duration", "12", "--embedded", "--log", tmp_path / "r.mcap", "--json")
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout.strip().splitlines()[-1])
    assert rep["strategy_why"].startswith("default") and rep["strategy"] == "BM13"
    # the reference is BM5 offline on the same cycle and set-up
    nedc = get_cycle("nedc").truncated(12)
    bm5 = simulate(nedc, params, PlantOptions(), ecu_factory(cal, "BM5"), "BM5", reference=False)
    assert rep["reference_dsoc_pct"] == pytest.approx(bm5.report["dsoc_pct"], rel=1e-9)
    assert rep["dsoc_imp_pct"] == pytest.approx(improvement_pct(rep["dsoc_pct"], rep["reference_dsoc_pct"]))
    assert rep["wall_total_s"] >= rep["wall_s"]
    p = opener("run", "--cycle", "nedc", "--duration", "3", "--embedded", "--log", tmp_path / "n.mcap",
               "--no-reference")
    assert p.returncode == 0, p.stderr
    assert "ΔSOC_imp vs BM5 (50:50)    - (--no-reference)" in p.stdout
