"""resEMS estimator service."""
