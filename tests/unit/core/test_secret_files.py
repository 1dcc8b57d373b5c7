"""Secrets from files (issue 28 item 4): every secret setting of every settings class is also
read from the file ``EMS_<NAME>_FILE`` names. The generic ones (database URLs, the password)
once, in the shared settings base; the API token through its own field ``api_token_file``
(``shared.tokens``): a JSON token file or a plain-text one, read again when it changes, and
winning over ``EMS_API_TOKEN`` (the token file's design, issue 26)."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest
from pydantic_settings import BaseSettings

import services
from services.datastore.settings import DatastoreSettings
from shared.errors import InvalidInput
from shared.settings import (
    FILE_SUFFIX,
    SecretFileError,
    ServiceSettings,
    own_file_field,
    secret_fields,
)
from shared.tokens import MIN_TOKEN_CHARS, TokenFile

SECRET_WORDS = ("token", "password", "secret", "database_url")
"""A field whose name says it holds one of these must be declared a secret."""
# a length, a duration, and the paths of token files that hold hashes or re-read tokens
# themselves (shared.auth's store, a service's own token file: read by shared.tokens)
NOT_SECRETS = {"gateway_min_token_chars", "token_grace_s", "token_store_file",
               "client_token_file"}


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
GENERIC = [(cls, name) for cls, name in CASES if own_file_field(cls, name) is None]
"""The secrets SecretFilesSource reads (all but the token, which has its own file field)."""
TOKEN = "t0ken-from-a-secret-" + "x" * 23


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
        owned_files = {own_file_field(cls, n) for n in secret_fields(cls)}
        for field in cls.model_fields:
            if field in owned_files:   # the path of a secret's file, not a secret
                continue
            if field not in NOT_SECRETS and any(w in field for w in SECRET_WORDS):
                assert field in secret_fields(cls), f"{cls.__name__}.{field} is no SECRET"
    assert set(secret_fields(DatastoreSettings)) == {"api_token", "database_url",
                                                     "database_password", "alarm_webhook_url"}


@pytest.mark.parametrize(("cls", "name"), CASES,
                         ids=[f"{c.__name__}.{n}" for c, n in CASES])
def test_each_secret_from_its_file(cls: type[BaseSettings], name: str, tmp_path: Path,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    value = ("sqlite:///x.db" if name.endswith("database_url")
             else f"https://hooks.example/alarms?key={TOKEN}" if name.endswith("_url")
             else TOKEN)
    secret = tmp_path / "secret"
    secret.write_text(value + "\n")    # as `echo` and most editors write it
    monkeypatch.setenv(f"EMS_{name.upper()}_FILE", str(secret))
    if name == "database_password":     # a password needs a URL to go into
        monkeypatch.setenv("EMS_DATABASE_URL", "postgresql+psycopg://ems@db:5432/resems")
    settings = cls()
    if own_file_field(cls, name) is None:
        assert getattr(settings, name) == value
    else:   # the token: the file is its field's, and the tokens are the file's
        assert name == "api_token" and isinstance(settings, ServiceSettings)
        assert settings.api_token is None and settings.api_token_file == secret
        tokens = settings.api_tokens()
        assert isinstance(tokens, TokenFile)
        assert tokens.current() == value and tokens.accepted() == [value]


def test_only_the_token_has_a_file_field_of_its_own() -> None:
    owned = {(cls.__name__, name) for cls, name in CASES if own_file_field(cls, name)}
    assert owned == {(cls.__name__, "api_token") for cls in CLASSES
                     if issubclass(cls, ServiceSettings)}
    for cls in CLASSES:
        if issubclass(cls, ServiceSettings):
            assert own_file_field(cls, "api_token") == "api_token_file"


@pytest.mark.parametrize(("cls", "name"), GENERIC,
                         ids=[f"{c.__name__}.{n}" for c, n in GENERIC])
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


def test_for_the_token_the_file_wins(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """EMS_API_TOKEN and EMS_API_TOKEN_FILE both: the file's token, as with a JSON token file
    (``ems up`` hands out the file; a stale EMS_API_TOKEN of a shell must not undo a
    rotation)."""
    secret = tmp_path / "token"
    secret.write_text(TOKEN + "\n")
    monkeypatch.setenv("EMS_API_TOKEN", "o" * 43)
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(secret))
    for cls in CLASSES:
        if issubclass(cls, ServiceSettings):
            settings = cls(**({"database_url": "postgresql+psycopg://ems@db:5432/r"}
                              if "database_password" in cls.model_fields else {}))
            assert settings.api_tokens().accepted() == [TOKEN], cls


def test_unreadable_and_empty_files_are_errors(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "nope"
    monkeypatch.setenv("EMS_DATABASE_URL_FILE", str(missing))
    with pytest.raises(SecretFileError, match=rf"EMS_DATABASE_URL_FILE={missing}: cannot read "
                                              r"it \(No such file or directory\)"):
        DatastoreSettings()
    monkeypatch.setenv("EMS_DATABASE_URL_FILE", str(tmp_path))   # a directory
    with pytest.raises(SecretFileError, match="cannot read it"):
        DatastoreSettings()
    empty = tmp_path / "empty"
    empty.write_text("\n")
    monkeypatch.setenv("EMS_DATABASE_URL_FILE", str(empty))
    with pytest.raises(SecretFileError, match="the file is empty"):
        DatastoreSettings()
    monkeypatch.delenv("EMS_DATABASE_URL_FILE")
    # the token file: the settings hold its path; its tokens are read where they are used
    # (a service's start, a client's), and a file that is not there stops that
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(missing))
    with pytest.raises(InvalidInput, match=f"no token file at {missing}"):
        ServiceSettings().api_tokens()
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(tmp_path))
    with pytest.raises(InvalidInput, match="cannot read the token file"):
        ServiceSettings().api_tokens()
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(empty))
    with pytest.raises(InvalidInput, match="is empty"):
        ServiceSettings().api_tokens()


def test_only_the_trailing_newline_is_stripped(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "url"
    for content, value in (("u\n", "u"), ("u\r\n", "u"), ("u", "u"),
                           (" a b \n", " a b "), ("u\n\n", "u\n")):
        secret.write_text(content, newline="")
        monkeypatch.setenv("EMS_DATABASE_URL_FILE", str(secret))
        assert DatastoreSettings().database_url == value, repr(content)
    monkeypatch.delenv("EMS_DATABASE_URL_FILE")
    token = tmp_path / "token"
    for content in (TOKEN + "\n", TOKEN + "\r\n", TOKEN):
        token.write_text(content, newline="")
        monkeypatch.setenv("EMS_API_TOKEN_FILE", str(token))
        assert ServiceSettings().api_tokens().current() == TOKEN, repr(content)


def test_the_file_is_read_once_when_the_settings_are_built(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "url"
    secret.write_text("first\n")
    monkeypatch.setenv("EMS_DATABASE_URL_FILE", str(secret))
    settings = DatastoreSettings()
    secret.write_text("second\n")
    assert settings.database_url == "first" and DatastoreSettings().database_url == "second"


def test_a_plain_token_file_is_read_again_when_it_changes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Unlike the generic secrets: a running service follows its token file, plain or JSON
    (a Kubernetes secret updated in place)."""
    secret = tmp_path / "token"
    secret.write_text(TOKEN + "\n")
    monkeypatch.setenv("EMS_API_TOKEN_FILE", str(secret))
    tokens = ServiceSettings().api_tokens()
    assert tokens.current() == TOKEN
    secret.write_text("n" * MIN_TOKEN_CHARS + "\n")
    assert tokens.current() == "n" * MIN_TOKEN_CHARS and not tokens.accepts(TOKEN)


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
