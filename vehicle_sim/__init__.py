"""Vehicle simulator: the e-4WD prototype plant of the thesis, and the bench around it."""

import dbc  # noqa: F401  # python-can imported without asammdf first (dbc/pycan.py)

__version__ = "0.1.0"
