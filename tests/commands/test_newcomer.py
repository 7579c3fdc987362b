"""What a new user meets first: --version, a description and help text on every command,
option and argument, and one rule for where the logs go (config.log_dir)."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


def _pyproject_version(root: Path) -> str:
    return tomllib.loads((root / "pyproject.toml").read_text())["project"]["version"]


@pytest.mark.parametrize("program", [["-m", "vehicle_sim.commands"], ["-m", "firmware_py"], ["-m", "vehicle_sim"],
                                     ["-m", "vehicle_sim.commands", "run"], ["-m", "vehicle_sim.commands", "ecu"]])
def test_version_on_stdout_exit_0(program, root):
    import subprocess

    proc = subprocess.run([sys.executable, *program, "--version"], capture_output=True, text=True, cwd=root, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    m = re.fullmatch(r"opener-hil (\S+) \(python-can (\S+), Python (\S+)\)\n", proc.stdout)
    assert m, proc.stdout
    assert m[1] == _pyproject_version(root)  # the installed version is the pyproject's, not a stale copy
    import can

    assert m[2] == can.__version__


def test_the_version_has_one_source_the_pyproject(root):
    """No package writes its version down: both read the installed metadata, which pip took from
    pyproject.toml."""
    import firmware_py
    import vehicle_sim

    assert firmware_py.__version__ == vehicle_sim.__version__ == _pyproject_version(root)
    for pkg in ("firmware_py", "vehicle_sim", "dbc"):
        assert not re.search(r"^__version__\s*=", (root / pkg / "__init__.py").read_text(), re.M), pkg


def _undocumented(parser: argparse.ArgumentParser, name: str) -> list[str]:
    """Every command without a description, every option or argument without help, under ``parser``."""
    out = [] if parser.description else [f"{name}: no description"]
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sub, sp in a.choices.items():
                out += _undocumented(sp, f"{name} {sub}")
        elif not a.help or a.help == argparse.SUPPRESS:
            out.append(f"{name} {'/'.join(a.option_strings) or a.dest}: no help")
    return out


def test_every_command_option_and_argument_is_described():
    import firmware_py.__main__ as ecu_main
    from vehicle_sim.commands import build_parser
    from vehicle_sim.node import main as plant_main

    missing = (_undocumented(build_parser(), "opener") + _undocumented(ecu_main.build_parser(), "python -m firmware_py")
               + _undocumented(plant_main.build_parser(), "python -m vehicle_sim"))
    assert missing == []


def test_the_rule_is_caught_when_broken():
    """The check above finds an option without help (it would pass on anything otherwise)."""
    p = argparse.ArgumentParser(prog="x", description="d")
    p.add_argument("--bare")
    sub = p.add_subparsers().add_parser("cmd")
    sub.add_argument("arg", help="documented")
    assert _undocumented(p, "x") == ["x --bare: no help", "x cmd: no description"]


def test_a_command_help_starts_with_its_description(opener):
    r = opener("run", "--help")
    assert r.returncode == 0
    assert "the main job: ECU + plant + recorder over CAN" in r.stdout
    assert "$OPENER_LOG_DIR, else ./logs" in " ".join(r.stdout.split())  # the log-location rule is in -h


def _run_log(result) -> Path:
    assert result.returncode == 0, result.stderr
    return Path(json.loads(result.stdout.splitlines()[-1])["log"])


def test_logs_go_to_the_working_directory(tmp_path, opener_in, golden):
    """Without --log and without $OPENER_LOG_DIR: ./logs of the folder the user stands in,
    never the package's own folder."""
    r = opener_in(tmp_path, "run", "--embedded", "--cycle", "nedc", "--duration", "1", "--json")
    log = _run_log(r)
    assert (tmp_path / log).resolve().parent == (tmp_path / "logs").resolve()
    assert (tmp_path / log).stat().st_size > 0
    # and an analysis without --out goes beside them: logs/analysis (of the golden log: the
    # first second of NEDC stands still, nothing to analyse)
    a = opener_in(tmp_path, "analyze", str(golden), "--no-plots", "--quiet", "--json")
    assert a.returncode == 0, a.stderr
    assert (tmp_path / "logs" / "analysis").is_dir()
    assert any((tmp_path / "logs" / "analysis").iterdir())


def test_opener_log_dir_overrides(tmp_path, opener_in, monkeypatch):
    where = tmp_path / "elsewhere" / "runs"
    monkeypatch.setenv("OPENER_LOG_DIR", str(where))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    log = _run_log(opener_in(cwd, "run", "--embedded", "--cycle", "nedc", "--duration", "1", "--json"))
    assert log.resolve().parent == where.resolve()
    assert not (cwd / "logs").exists()


def _options(p: argparse.ArgumentParser) -> list[tuple]:
    return [(tuple(a.option_strings), a.dest, a.default, a.help) for a in p._actions]


def test_a_command_parsed_alone_is_the_command_of_the_whole_parser():
    """opener builds only the parser of the command it runs (a run skips the other
    commands' imports); that parser is the same as the one in opener --help's."""
    from vehicle_sim.commands import COMMAND_MODULES, build_parser

    whole = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert sorted(whole) == sorted(m.replace("_", "-") for m in COMMAND_MODULES)
    for module in COMMAND_MODULES:
        alone = next(a for a in build_parser(module)._actions if isinstance(a, argparse._SubParsersAction)).choices
        name = module.replace("_", "-")
        assert list(alone) == [name]
        assert _options(alone[name]) == _options(whole[name]) and alone[name].description == whole[name].description


def test_an_offline_run_does_not_import_the_rig_the_logs_or_scipy(root):
    """What `opener simulate` loads: the plant, the ECU and the report, not the MCAP reader, the
    CAN rig or scipy.signal (seconds of a short run's start)."""
    import subprocess

    code = ("import sys\nfrom vehicle_sim.commands import main\n"
            "rc = main(['simulate', '--cycle', 'nedc', '--duration', '2', '--no-reference', '--json'])\n"
            "print(sorted(m for m in sys.modules if m.startswith(('mcap', 'scipy', 'vehicle_sim.bench.rig', "
            "'vehicle_sim.bench.logs', 'firmware_py.runtime', 'matplotlib'))), file=sys.stderr)\nsys.exit(rc)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["cycle"] == "nedc"
    assert proc.stderr.strip().splitlines()[-1] == "[]"


def test_every_option_that_has_a_default_says_it_in_its_help():
    """A user reading ``opener CMD --help`` learns what happens without the option: every option
    whose default is a value (not None, not a flag's False) names it in its help."""
    import argparse

    from vehicle_sim.commands import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    silent = []
    for name, p in sub.choices.items():
        for a in p._actions:
            if (not a.option_strings or a.help in (None, argparse.SUPPRESS) or a.default in (None, False)
                    or a.default is argparse.SUPPRESS
                    or isinstance(a, (argparse._HelpAction, argparse._VersionAction, argparse._StoreTrueAction))):
                continue
            if "default" not in a.help:
                silent.append(f"opener {name} {'/'.join(a.option_strings)} (default {a.default!r})")
    assert not silent, silent
