"""Logs of the bus: the MCAP writer and reader (``mcap_log``), python-can's
``.mcap`` plugin (``mcap_can``), the lock-step tick walker shared by
everything that reads a log tick by tick (``ticks``), and replay (``replay``)."""
