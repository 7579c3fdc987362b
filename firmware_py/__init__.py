"""Energy-manager firmware (the ECU).

Its algorithms are pure functions of inputs and state: ``energy_manager`` (one 10 ms step),
``split`` (the lookup-table torque split and its hysteresis), ``predictor`` (the ANN switch
predictor), ``observer`` (the thermal observer, eq. 4.6), ``supervision`` (input supervision
and safe states), ``limits``, ``calibration``/``calfile`` and ``signals``. Around them, the
process shell: ``can_io`` (frames to inputs, outputs to frames), ``runtime`` (the bus and the
clock: lock-step and real time), ``scheduler`` and ``shell`` (shared with the plant's node),
the XCP slave (``xcp``, ``xcp_image``, ``a2l``) and ``__main__``.
"""

import dbc  # noqa: F401  # python-can imported without asammdf first (dbc/pycan.py)


def __getattr__(name: str) -> str:
    # The version has one source, pyproject.toml, read from the installed metadata when asked
    # (not at import: the ECU's start does not pay for the metadata scan).
    if name == "__version__":
        return dbc.project_version()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
