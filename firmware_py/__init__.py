"""Energy-manager firmware (the ECU): algorithms as pure functions of inputs and state."""

import dbc  # noqa: F401  # python-can imported without asammdf first (dbc/pycan.py)

__version__ = "0.1.0"
