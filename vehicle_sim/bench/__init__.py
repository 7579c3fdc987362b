"""The bench: what drives the plant (driver, controller under test, recording,
studies). The bench may use both the plant and the ECU; the ECU never uses it."""
