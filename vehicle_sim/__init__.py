"""Vehicle simulator: the e-4WD prototype plant of the thesis, and the bench around it."""

import dbc  # noqa: F401  # python-can imported without asammdf first (dbc/common/pycan.py)


def __getattr__(name: str) -> str:
    # The version has one source, pyproject.toml, read from the installed metadata when asked
    # (not at import: the ECU's start does not pay for the metadata scan).
    if name == "__version__":
        from dbc.common.cli import project_version

        return project_version()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
