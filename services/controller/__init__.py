"""resEMS controller service."""
