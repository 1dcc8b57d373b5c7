"""Secrets from files (issue 28 item 4): every secret setting of every settings class is also
read from the file ``EMS_<NAME>_FILE`` names, once, in the shared settings base."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest
from pydantic_settings import BaseSettings

import services
from services.datastore.settings import DatastoreSettings
from shared.settings import FILE_SUFFIX, SecretFileError, ServiceSettings, secret_fields

SECRET_WORDS = ("token", "password", "secret", "database_url")
"""A field whose name says it holds one of these must be declared a secret."""
NOT_SECRETS = {"gateway_min_token_chars"}   # a length, not a token


def _settings_classes() -> list[type[BaseSettings]]:
    """Every pydantic-settings class of the services and of shared.settings."""
    found: dict[str, type[BaseSettings]] = {"ServiceSettings": ServiceSettings}
    for mod in pkgutil.walk_packages(services.__path__, "services."):
        if not mod.name.endswith(".settings") and not mod.name.endswith(".config"):
            continue
        module = importlib.import_module(mod.name)
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, BaseSettings) and cls.__module__ == module.__name__:
                found[f"{cls.__module__}.{cls.__name__}"] = cls
    return list(found.values())


CLASSES = _settings_classes()
CASES = [(cls, name) for cls in CLASSES for name in secret_fields(cls)]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for _cls, name in CASES:
        for var in (f"EMS_{name.upper()}", f"EMS_{name.upper()}{FILE_SUFFIX}"):
            monkeypatch.delenv(var, raising=False)


def test_the_secrets_are_declared_in_every_class() -> None:
    names = {cls.__name__ for cls in CLASSES}
    assert {"DatastoreSettings", "EstimatorSettings", "TwinSettings", "ControllerSettings",
            "GatewaySettings", "UiSettings", "OrchestratorSettings",
            "VBuildingSettings"} <= names
    for cls in CLASSES:
        if issubclass(cls, ServiceSettings):
            assert "api_token" in secret_fields(cls), cls
        for field in cls.model_fields:
            if field not in NOT_SECRETS and any(w in field for w in SECRET_WORDS):
                assert field in secret_fields(cls), f"{cls.__name__}.{field} is no SECRET"
    assert set(secret_fields(DatastoreSettings)) == {"api_token", "database_url",
                                                     "database_password"}


@pytest.mark.parametrize(("cls", "name"), CASES,
                         ids=[f"{c.__name__}.{n}" for c, n in CASES])
def test_each_secret_from_its_file(cls: type[BaseSettings], name: str, tmp_path: Path,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    value = "sqlite:///x.db" if name.endswith("database_url") else "s3cr3t value"
    secret = tmp_path / "secret"
    secret.write_text(value + "\n")    # as `echo` and most editors write it
    monkeypatch.setenv(f"EMS_{name.upper()}_FILE", str(secret))
    if name == "database_password":     # a password needs a URL to go into
        monkeypatch.setenv("EMS_DATABASE_URL", "postgresql+psycopg://ems@db:5432/resems")
    settings = cls()
    assert getattr(settings, name) == value


@pytest.mark.parametrize(("cls", "name"), CASES,
                         ids=[f"{c.__name__}.{n}" for c, n in CASES])
def test_both_given_is_an_error_naming_them(cls: type[BaseSettings], name: str,
                                            tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "secret"
    secret.write_text("from-file")
    var = f"EMS_{name.upper()}"
    monkeypatch.setenv(var, "from-env")
    monkeypatch.setenv(var + "_FILE", str(secret))
    with pytest.raises(SecretFileError, match=f"both {var} and {var}_FILE are set"):
        cls()


def test_unreadable_and_empty_files_are_errors(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "nope"
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(missing))
    with pytest.raises(SecretFileError, match=rf"EMS_API_TOKEN_FILE={missing}: cannot read it "
                                              r"\(No such file or directory\)"):
        ServiceSettings()
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(tmp_path))   # a directory
    with pytest.raises(SecretFileError, match="cannot read it"):
        ServiceSettings()
    empty = tmp_path / "empty"
    empty.write_text("\n")
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(empty))
    with pytest.raises(SecretFileError, match="the file is empty"):
        ServiceSettings()


def test_only_the_trailing_newline_is_stripped(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "token"
    for content, value in (("tok\n", "tok"), ("tok\r\n", "tok"), ("tok", "tok"),
                           (" a b \n", " a b "), ("tok\n\n", "tok\n")):
        secret.write_text(content, newline="")
        monkeypatch.setenv("EMS_API_TOKEN_FILE", str(secret))
        assert ServiceSettings().api_token == value, repr(content)


def test_the_file_is_read_once_when_the_settings_are_built(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "token"
    secret.write_text("first\n")
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(secret))
    settings = ServiceSettings()
    secret.write_text("second\n")
    assert settings.api_token == "first" and ServiceSettings().api_token == "second"


def test_the_database_password_goes_into_the_url(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    pw = tmp_path / "pw"
    pw.write_text("p@ss:w/rd\n")   # characters a URL has to escape
    monkeypatch.setenv("EMS_DATABASE_PASSWORD_FILE", str(pw))
    monkeypatch.setenv("EMS_DATABASE_URL", "postgresql+psycopg://ems@db:5432/resems")
    url = DatastoreSettings().resolved_database_url()
    assert url == "postgresql+psycopg://ems:p%40ss%3Aw%2Frd@db:5432/resems"
    from sqlalchemy.engine import make_url

    assert make_url(url).password == "p@ss:w/rd"
    # a URL that already carries a password and a password besides: which one? Refused.
    monkeypatch.setenv("EMS_DATABASE_URL", "postgresql+psycopg://ems:other@db:5432/resems")
    with pytest.raises(ValueError, match="carries a password and EMS_DATABASE_PASSWORD"):
        DatastoreSettings()
    monkeypatch.delenv("EMS_DATABASE_URL")
    with pytest.raises(ValueError, match="EMS_DATABASE_PASSWORD needs EMS_DATABASE_URL"):
        DatastoreSettings()
