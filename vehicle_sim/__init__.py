"""Vehicle simulator: the e-4WD prototype plant of the thesis, and the bench around it."""

__version__ = "0.1.0"
