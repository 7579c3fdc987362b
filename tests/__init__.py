"""The test suite, one package per part of the project: dbc/, firmware/ (firmware_py),
plant/ (the plant and what drives it), bench/ (rig, logs, studies, offline runs) and
commands/ (the ``opener`` command line); test_architecture.py, about all of them, here.

Packages, not plain directories: pytest (rootdir-based ``prepend`` import mode) then imports
``tests.dbc.test_dbc`` with the repository's root on ``sys.path``. A bare ``tests/dbc/``
would put ``tests/`` on the path, where its ``dbc/`` would shadow the ``dbc`` package (as a
namespace package) under an editable install.
"""
