"""resEMS twin service."""
