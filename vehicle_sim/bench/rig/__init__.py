"""The rig: the ECU, the plant and the recorder on one bus (``session``: two
processes, or embedded in one on python-can's virtual bus), the test-track
runs of chapter 5 (``track``) and the fault matrix (``fault_matrix``)."""
