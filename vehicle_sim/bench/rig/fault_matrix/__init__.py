"""The fault matrix: each scenario a run of the rig with faults injected, and its expected reaction.

A scenario is a closed-loop run (``opener run``) with ``--fault`` specs; the
reaction is read back from the run's MCAP log - the ECU's state per step
(/ecu/state), the plant's frames per tick, the plant's report - so it is
measured the same way for one process or two. Times are in lock-step ticks
(10 ms) from the fault's start.

The modules, in the order a scenario goes through them:

* ``scenarios`` - every scenario (``SCENARIOS``), its faults and its expected
  reaction, in words and as ``Expect``;
* ``run`` - a scenario's run of the rig (``run_scenario``), and the attack-free
  run an attack's torque is held against (``baseline_run``);
* ``judge`` - the reaction read back from the run's log into an ``Outcome``
  (``analyse``) and checked against the expectation (``judge``);
* ``report`` - the matrix as a table (``format_matrix``, docs/fault_matrix.md)
  and an outcome as JSON (``outcome_dict``), for scripts/fault_matrix.py.

Nothing is re-exported here: import a name from the module that owns it.
"""
