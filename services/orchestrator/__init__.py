"""resEMS orchestrator service."""
