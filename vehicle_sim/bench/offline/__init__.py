"""Offline runs in-process: one run and its report (``simulate``), designs on
cycles as sweeps (``designs``, over ``executors``), the ECU driven by the
plant's sensors (``ecu_adapter``), bench reference policies (``policies``),
the plant's validation runs, full-throttle performance and plots."""
