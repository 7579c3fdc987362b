"""The ``opener`` command: one module per subcommand, shared options in ``options``."""
