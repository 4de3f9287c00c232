"""`sar bench ...`: one module a bench, each defining `add_commands(sub, bench)` (sar_app.cli),
plus the load generators and stand-ins the benches start (cpu_hog, fake_vehicle, gs_harness)."""
