"""XCP on CAN in the ECU: the slave (``slave``), the memory image it serves (``image``: the
calibration and the measurements at fixed addresses) and the A2L that describes that image
(``a2l``), written from the same layout so the two cannot disagree (docs/xcp.md)."""
