"""The rig: the ECU, the plant and the recorder on one bus.

``config`` (what a run is given, where its log goes), ``session.run`` (one run:
``two_process`` on a real bus, or ``embedded`` in one process on python-can's
virtual bus), ``report`` (the run's report), the test-track runs of chapter 5
(``track``) and the fault matrix (``fault_matrix``)."""
