"""Alembic migrations of the model registry (run by ``Registry`` at start, see ``registry.upgrade``)."""
