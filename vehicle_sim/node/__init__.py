"""The plant as a node on the CAN bus: ``python -m vehicle_sim``.

``can_node`` holds the lock-step and real-time masters (the plant paces the
run), ``signals`` maps the plant's sensors to the DBC's signals, ``main`` is
the process shell (options, bus, signals, report)."""
