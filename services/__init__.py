"""The resEMS services: twin, controller, estimator, datastore, orchestrator."""
