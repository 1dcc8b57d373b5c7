"""Alembic environment of the model registry: runs on the connection ``registry.upgrade`` hands over.

From the command line (``alembic -c services/estimator/alembic.ini upgrade head``) it builds
an engine from ``sqlalchemy.url`` or, when that is empty, from the estimator settings
(``EMS_ESTIMATOR_DATABASE_URL``, else the SQLite file in ``EMS_DATA_DIR``).

The version table is ``estimator_alembic_version``, not alembic's default: the registry may
share one PostgreSQL database with the datastore, whose migrations own ``alembic_version``.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection

from services.estimator.registry import VERSION_TABLE, Base

config = context.config


def _run(connection: Connection) -> None:
    context.configure(connection=connection, target_metadata=Base.metadata,
                      version_table=VERSION_TABLE,
                      render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    from services.estimator.registry import make_engine, migration_connection
    from services.estimator.settings import EstimatorSettings

    url = config.get_main_option("sqlalchemy.url") or EstimatorSettings().registry_url
    engine = make_engine(url)
    try:
        with migration_connection(engine) as conn:
            _run(conn)
    finally:
        engine.dispose()


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"),
                      target_metadata=Base.metadata, version_table=VERSION_TABLE,
                      literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
