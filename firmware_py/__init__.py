"""Energy-manager firmware (the ECU).

``core``: its algorithms, pure functions of inputs and state (one 10 ms step, the torque
split and its hysteresis, the ANN switch predictor, the thermal observer of eq. 4.6, input
supervision and safe states, the calibration and its envelope); they import no python-can.
``xcp``: the XCP slave, its memory image and the A2L. Around them, the process shell:
``can_io`` (frames to inputs, outputs to frames), ``runtime`` (the bus and the clock:
lock-step and real time) and ``__main__`` (``python -m firmware_py``).
"""

import dbc  # noqa: F401  # python-can imported without asammdf first (dbc/common/pycan.py)


def __getattr__(name: str) -> str:
    # The version has one source, pyproject.toml, read from the installed metadata when asked
    # (not at import: the ECU's start does not pay for the metadata scan).
    if name == "__version__":
        from dbc.common.cli import project_version

        return project_version()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
