"""The bus a node of the rig is on: what both nodes share that is not the communication matrix.

* ``options``: python-can's bus options and configuration, resolved to one dict;
* ``opening``: ``open_bus`` (one line when the bus is not there), receive buffers, queue drops;
* ``filters``: the acceptance filters of a node (the DBC's receive list of it);
* ``frames``: the frame type, a send that backs off and a receive that never raises;
* ``faults``: fault specs and scenarios (``--fault``, ``--scenario``), checked when read;
* ``faulty``: ``FaultyBus``, the bus wrapper that applies them to what a node sends;
* ``keys``: the SecOC key files a node runs with;
* ``node``: how a node starts on its bus (the steps both processes share).

It sits above dbc's matrix (the DBC, codec, E2E, SecOC's protocol, lock-step frames)
and below both nodes; import-linter checks both.
"""
