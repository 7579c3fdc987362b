"""Energy-manager firmware (the ECU): algorithms as pure functions of inputs and state."""

__version__ = "0.1.0"
