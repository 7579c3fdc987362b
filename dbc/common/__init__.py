"""What every part of the rig shares that is neither the matrix nor a bus: the bottom layer.

* ``errors``: the one-line error every command prints, and the exit codes;
* ``units``: the tick (10 ms) and unit conversions;
* ``tomlfile``: reading TOML as hostile input (size, depth and key caps, one-line refusals);
* ``cli``: the command-line helpers of both nodes and ``opener`` (checked numbers, one-line
  errors, ``--version``, ``--debug``);
* ``rate``: the rate keeper of a real-time node (sleep to a deadline, a quiet interpreter);
* ``pycan``: how python-can is imported (its MF4 plugin hidden until asked for).

It imports nothing of the rig above it (import-linter checks it).
"""
