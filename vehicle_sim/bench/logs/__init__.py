"""Logs of the bus: the MCAP log's topics and records (``mcap_schema``), its writer
(``mcap_writer``, and its fast path into mcap's writer, ``mcap_fast``) and its reader
(``mcap_reader``), python-can's ``.mcap`` plugin (``mcap_can``), the lock-step
tick walker shared by everything that reads a log tick by tick (``ticks``), and
replay (``replay``)."""
