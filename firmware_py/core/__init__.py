"""The energy manager's algorithms: pure functions of inputs and state, no bus and no clock.

``energy_manager`` (one 10 ms step: torque demand, split, derating, safe states), ``split``
(the lookup-table torque split and its time and threshold hysteresis), ``predictor`` (the ANN
switch predictor), ``observer`` (the thermal observer, eq. 4.6), ``supervision`` (input
supervision and safe states), ``limits`` (the motors' and battery's limits), ``calibration``
and ``calfile`` (the calibration and its safety envelope, read as hostile input) and
``signals`` (the inputs and outputs of a step). None of it imports python-can (import-linter
checks it): frames and time come from the process shell around it.
"""
