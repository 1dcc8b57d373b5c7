"""Alembic migrations of the datastore (run by the app at start, see ``db.upgrade``)."""
