"""The orchestrator's commands: parse, call the core, print. Nothing outside this package
imports it (but `services/cli.py`, which registers them)."""
