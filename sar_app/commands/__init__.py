"""`sar` subcommands, one module an area; each defines `add_commands(sub, bench)` (sar_app.cli)."""
