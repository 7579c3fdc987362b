"""Command-line conventions shared by every entry point (opener, python -m firmware_py, python -m vehicle_sim)."""

from __future__ import annotations

import argparse


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (what is wrong, where to look), like every
    other error of the project; ``--help`` still shows the full usage."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")
