"""Tiny service apps on shared.service for testing process management without real services."""

from __future__ import annotations

from typing import Annotated

from fastapi import FastAPI

from shared.service import create_service_app
from shared.settings import SECRET, ClientUrls, ServiceSettings


class FakeSettings(ServiceSettings):
    # a secret like the datastore's own: `ems up` hands it over as EMS_DATABASE_URL_FILE
    database_url: Annotated[str | None, SECRET] = None


def _app(name: str, *, ready: bool = True) -> FastAPI:
    # these apps stand in for services in tests of process management: their reads (/ready,
    # /settings) are open on loopback; their writes still need the stack's token (issue 28)
    settings = FakeSettings(allow_anonymous_reads=True)
    urls = ClientUrls()

    async def check(_: FastAPI) -> dict[str, bool]:
        return {"dependency": ready}

    app = create_service_app(service=name, settings=settings, description=f"fake {name}",
                             ready_check=check)

    @app.get("/settings")
    async def seen() -> dict[str, object]:
        return {"api_token": settings.api_token, "data_dir": str(settings.data_dir),
                "api_token_file": str(settings.api_token_file or "") or None,
                "database_url": settings.database_url, **urls.model_dump()}

    @app.post("/write")
    async def write() -> dict[str, bool]:
        return {"written": True}

    return app


def create_datastore() -> FastAPI:
    return _app("datastore")


def create_estimator() -> FastAPI:
    return _app("estimator")


def create_twin() -> FastAPI:
    return _app("twin")


def create_controller() -> FastAPI:
    return _app("controller")


def create_never_ready() -> FastAPI:
    return _app("never-ready", ready=False)


def create_broken() -> FastAPI:
    raise RuntimeError("this service cannot start: broken on purpose")
