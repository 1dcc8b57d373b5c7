"""Alembic environment: runs on the connection the datastore hands over (``db.upgrade``).

From the command line (``alembic -c services/datastore/alembic.ini upgrade head``) it builds
an engine from ``sqlalchemy.url`` or ``EMS_DATABASE_URL`` through the datastore settings.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection

from services.datastore.tables import metadata

config = context.config


def _run(connection: Connection) -> None:
    context.configure(connection=connection, target_metadata=metadata,
                      render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    from services.datastore.db import Database
    from services.datastore.settings import DatastoreSettings

    settings = DatastoreSettings()
    url = config.get_main_option("sqlalchemy.url")
    if url:
        settings = settings.model_copy(update={"database_url": url})
    db = Database(settings, migrate=False)
    try:
        with db.locked_begin() as conn:
            _run(conn)
    finally:
        db.dispose()


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=metadata,
                      literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
