"""`sar bench ...`: one module a bench, each registering itself with the harness
(sar_app/bench/harness.py: one registration, one --json, one result record) from its
`add_commands(sub, bench)` (sar_app.cli); `sar bench report` (report.py) renders docs/MEASURED.md.
Beside them the load generators and stand-ins the benches start (cpu_hog, fake_vehicle,
gs_harness)."""
