"""The applications: the `sar` command line, the composition of the whole config, the launcher
that starts the stack's processes, `sar demo` and every bench.

The top layer: it may import services, ground_station, services.shared and services.common;
nothing imports it but tests (docs/ARCHITECTURE.md "Package map", tests/test_layers.py).
"""
