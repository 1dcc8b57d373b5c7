"""docker-compose.yml and the Dockerfile describe the topology `ems up` starts (DESIGN §8).

Everything expected is derived from the code: the services and the environment from
``services.orchestrator.stack.processes``, the ports from ``shared.settings.DEFAULT_PORTS``, the
variable names from the settings classes' fields (``EMS_`` prefix).
"""

from __future__ import annotations

import importlib
import inspect
import json
import re
import shlex
from fnmatch import fnmatch
from pathlib import Path

import pytest
import yaml
from pydantic_settings import BaseSettings

from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc
from shared.settings import DEFAULT_PORTS, FILE_SUFFIX, ClientUrls, ServiceSettings, secret_fields

ROOT = Path(__file__).resolve().parents[3]
PREFIX = "EMS_"
CONTAINER_DATA_DIR = "/data"
TOKEN_SECRET = "ems_api_token"
DB_PASSWORD_SECRET = "ems_db_password"
ENV_DB_PASSWORD_FILE = "EMS_DATABASE_PASSWORD_FILE"
# compose binds 0.0.0.0 inside its private network: plain HTTP there is an explicit opt-in
ENV_ALLOW_PLAINTEXT = "EMS_ALLOW_PLAINTEXT"


def _shell(test: str | list[str]) -> str:
    """A health check's shell command. One string (the compose spec's ``CMD-SHELL`` form):
    podman-compose 1.0 mangles the arguments of a ``CMD`` list, and appends an override's list
    to the base file's instead of replacing it."""
    if isinstance(test, list):
        assert test[0] == "CMD-SHELL" and len(test) == 2, test
        return test[1]
    assert isinstance(test, str) and test
    return test


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _settings_classes(service: str) -> list[type[BaseSettings]]:
    """The pydantic-settings classes of ``services.<service>.settings`` (none if absent)."""
    try:
        module = importlib.import_module(f"services.{service}.settings")
    except ModuleNotFoundError:
        return []
    return [c for _, c in inspect.getmembers(module, inspect.isclass)
            if issubclass(c, BaseSettings) and c.__module__ == module.__name__]


def _env_names(cls: type[BaseSettings]) -> set[str]:
    """Every variable of ``cls``: its fields, and ``…_FILE`` of its secrets."""
    assert cls.model_config.get("env_prefix") == PREFIX, cls
    return {PREFIX + name.upper() for name in cls.model_fields} | {
        PREFIX + name.upper() + FILE_SUFFIX for name in secret_fields(cls)}


def _known_names() -> set[str]:
    names = _env_names(ServiceSettings) | _env_names(ClientUrls) | _env_names(OrchestratorSettings)
    for service in DEFAULT_PORTS:
        for cls in _settings_classes(service):
            names |= _env_names(cls)
    return names


def _topology_env(name: str) -> dict[str, str]:
    """What `ems up` gives service ``name``, as compose gives it: the database URL without its
    password, which comes from the secret file PostgreSQL shares (not the URL's file)."""
    urls = {n: f"http://{n}:{DEFAULT_PORTS[n]}" for n in proc.SERVICE_ORDER}
    env = proc.service_environment(name, api_token_file=f"/run/secrets/{TOKEN_SECRET}",
                                   data_dir=CONTAINER_DATA_DIR, urls=urls,
                                   database_url_file="/run/secrets/x")
    if env.pop(proc.ENV_DATABASE_URL_FILE, None) is not None:
        env.update({proc.ENV_DATABASE_URL: "u", ENV_DB_PASSWORD_FILE: "f"})
    return {**env, ENV_ALLOW_PLAINTEXT: "true"}


def test_the_same_services(compose: dict) -> None:
    assert set(proc.SERVICE_ORDER) <= set(DEFAULT_PORTS)
    assert set(compose["services"]) == {*proc.SERVICE_ORDER, proc.UI_SERVICE, "postgres",
                                        "orchestrator"}


@pytest.mark.parametrize("name", (*proc.SERVICE_ORDER, proc.UI_SERVICE))
def test_each_service_like_ems_up(compose: dict, name: str) -> None:
    svc = compose["services"][name]
    port = DEFAULT_PORTS[name]
    assert svc["command"] == ["serve", name, "--host", "0.0.0.0", "--port", str(port)]
    container_ports = {int(str(p).rsplit(":", 1)[-1]) for p in svc["ports"]}
    assert container_ports == {port}
    assert all(str(p).startswith("127.0.0.1:") for p in svc["ports"])  # loopback, like ems up
    test = _shell(svc["healthcheck"]["test"])
    assert shlex.split(test)[:2] == ["python", "-c"] and "urllib" in test
    assert f"http://127.0.0.1:{port}/health" in test
    # host ports: configurable, default the container's (docker-compose.yml's header)
    assert svc["ports"] == [f"127.0.0.1:${{EMS_{name.upper()}_PORT:-{port}}}:{port}"]

    env = svc["environment"]
    expected = _topology_env(name)
    assert set(env) == set(expected)
    for other in proc.SERVICE_ORDER:
        assert env[proc.url_env_name(other)] == expected[proc.url_env_name(other)]
    assert env[proc.ENV_DATA_DIR] == CONTAINER_DATA_DIR
    # the token is a secret file, never an environment value (nor a default)
    assert proc.ENV_API_TOKEN not in env
    assert env[proc.ENV_API_TOKEN_FILE] == f"/run/secrets/{TOKEN_SECRET}"
    assert TOKEN_SECRET in svc["secrets"]
    assert env[ENV_ALLOW_PLAINTEXT] == "true"
    assert any(v.endswith(":" + CONTAINER_DATA_DIR) for v in svc["volumes"])
    for dep, cond in svc["depends_on"].items():
        assert cond == {"condition": "service_healthy"}
        # dependencies start first in ems up too (it starts the ui last)
        order = (*proc.SERVICE_ORDER, proc.UI_SERVICE)
        assert dep == "postgres" or order.index(dep) < order.index(name)


def test_every_variable_is_a_setting_and_every_needed_one_is_given(compose: dict) -> None:
    known = _known_names()
    topology = {proc.ENV_API_TOKEN_FILE, proc.ENV_DATA_DIR, proc.ENV_DATABASE_URL,
                *(proc.url_env_name(n) for n in proc.SERVICE_ORDER)}
    for name, svc in compose["services"].items():
        if name == "postgres":
            continue
        unknown = {v for v in svc["environment"] if v.startswith(PREFIX)} - known
        assert not unknown, f"{name}: {unknown} are no settings field"
    for name in proc.SERVICE_ORDER:
        declared = set().union(*(_env_names(c) for c in _settings_classes(name))) & topology
        missing = declared - set(compose["services"][name]["environment"])
        assert not missing, f"{name} declares {missing} but is not given them"


def test_postgres_and_the_datastore_url(compose: dict) -> None:
    pg = compose["services"]["postgres"]
    assert "pg_isready" in _shell(pg["healthcheck"]["test"])
    ds = compose["services"]["datastore"]
    url = ds["environment"][proc.ENV_DATABASE_URL]
    # no password in the URL: both read it from one secret file
    assert re.match(r"postgresql\+psycopg://\w+@postgres:5432/\w+$", url)
    assert "POSTGRES_PASSWORD" not in pg["environment"]
    assert pg["environment"]["POSTGRES_PASSWORD_FILE"] == f"/run/secrets/{DB_PASSWORD_SECRET}"
    assert ds["environment"][ENV_DB_PASSWORD_FILE] == f"/run/secrets/{DB_PASSWORD_SECRET}"
    assert DB_PASSWORD_SECRET in pg["secrets"] and DB_PASSWORD_SECRET in ds["secrets"]
    for secret in (TOKEN_SECRET, DB_PASSWORD_SECRET):
        assert compose["secrets"][secret]["file"].startswith("${EMS_SECRETS_DIR:-./secrets}/")
    assert compose["services"]["datastore"]["depends_on"]["postgres"] == {
        "condition": "service_healthy"}


def test_orchestrator_profile_runs_the_quick_study(compose: dict) -> None:
    orch = compose["services"]["orchestrator"]
    assert orch["profiles"] and orch["command"] == ["study", "--quick"]
    expected = proc.client_environment(api_token="t", data_dir=CONTAINER_DATA_DIR,
                                       urls={n: "u" for n in proc.SERVICE_ORDER})
    expected = {proc.ENV_API_TOKEN_FILE if k == proc.ENV_API_TOKEN else k for k in expected}
    assert set(orch["environment"]) == expected | {ENV_ALLOW_PLAINTEXT}
    assert set(orch["depends_on"]) == set(proc.SERVICE_ORDER)
    assert all(c == {"condition": "service_healthy"} for c in orch["depends_on"].values())


def _dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out: list[tuple[str, str]] = []
    buf = ""
    for raw in (ROOT / "Dockerfile").read_text().splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def test_dockerfile_builds_the_one_image(compose: dict) -> None:
    ins = _dockerfile()
    # the base image is a build argument, python:3.11-slim unless given (deploy/base-images.sh)
    args = dict(a.split("=", 1) for i, a in ins if i == "ARG" and "=" in a)
    assert args["BASE_IMAGE"] == "python:3.11-slim"
    froms = [a for i, a in ins if i == "FROM"]
    assert froms and all(a.split()[0] == "${BASE_IMAGE}" for a in froms)
    runs = [a for i, a in ins if i == "RUN"]
    assert any("apt-get install" in r and re.search(r"\bgcc\b", r) for r in runs)
    assert any(re.search(r"pip install (--\S+ )*\.(\s|;|$)", r) for r in runs)
    assert json.loads(dict(ins)["ENTRYPOINT"]) == ["ems"]
    exposed = {int(p) for i, a in ins if i == "EXPOSE" for p in a.split()}
    assert exposed == {DEFAULT_PORTS[n] for n in proc.SERVICE_ORDER}
    envs = " ".join(a for i, a in ins if i == "ENV")
    assert f"EMS_DATA_DIR={CONTAINER_DATA_DIR}" in envs
    users = [a for i, a in ins if i == "USER"]
    assert users and users[-1] not in ("root", "0")
    # every service in compose runs this image
    images = {compose["services"][n]["image"] for n in (*proc.SERVICE_ORDER, "orchestrator")}
    assert images == {"${EMS_IMAGE:-resems:latest}"}
    for n in proc.SERVICE_ORDER:
        build = compose["services"][n]["build"]
        assert build["context"] == "."
        assert build["args"]["BASE_IMAGE"] == "${EMS_BASE_IMAGE:-python:3.11-slim}"


def _ignored(path: str, patterns: list[str]) -> bool:
    """.dockerignore's rule: the last matching pattern wins, ``!pattern`` re-includes."""
    out = False
    for pat in patterns:
        if fnmatch(path, pat.removeprefix("!")):
            out = not pat.startswith("!")
    return out


def test_dockerfile_copies_exist_and_are_not_ignored() -> None:
    ignored = [p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines()
               if p.strip() and not p.startswith("#")]
    for instr, args in _dockerfile():
        if instr != "COPY" or args.startswith("--from"):
            continue
        *sources, _dest = shlex.split(args)
        for src in sources:
            assert (ROOT / src).exists(), f"COPY {src}: no such file"
            assert not _ignored(src, ignored), f"COPY {src} is ignored"
    # pip install . reads the README named in pyproject.toml
    copied = " ".join(a for i, a in _dockerfile() if i == "COPY")
    assert "README.md" in copied and "setup.py" in copied and "pyproject.toml" in copied


def test_the_tls_override_turns_tls_on_for_every_service(compose: dict) -> None:
    """docker-compose.tls.yml: each service its own certificate from `ems certs init`, https
    between them, the CA and the client certificate for every client, plaintext off."""
    from services.orchestrator.stack.certs import CA_NAME, CERT_SERVICES, CLIENT_NAME

    tls = yaml.safe_load((ROOT / "docker-compose.tls.yml").read_text())
    assert set(tls["services"]) == {*proc.SERVICE_ORDER, proc.UI_SERVICE, "orchestrator"}
    for name, svc in tls["services"].items():
        env = svc["environment"]
        assert set(env) - {"EMS_UI_COOKIE_SECURE"} <= _known_names(), name
        assert env[ENV_ALLOW_PLAINTEXT] == "false"
        assert env["EMS_TLS_CA_FILE"] == f"/certs/{CA_NAME}.crt"
        assert env["EMS_TLS_CLIENT_CERT_FILE"] == f"/certs/{CLIENT_NAME}.crt"
        for other in proc.SERVICE_ORDER:
            assert env[proc.url_env_name(other)] == f"https://{other}:{DEFAULT_PORTS[other]}"
        # the base file's volumes, plus the certificates read-only
        assert set(compose["services"][name]["volumes"]) < set(svc["volumes"])
        assert any(v.endswith(":/certs:ro") and v.startswith("${EMS_TLS_DIR:?")
                   for v in svc["volumes"])
        if name == "orchestrator":
            continue
        assert name in CERT_SERVICES
        assert env["EMS_TLS_CERT_FILE"] == f"/certs/{name}.crt"
        assert env["EMS_TLS_KEY_FILE"] == f"/certs/{name}.key"
        test = _shell(svc["healthcheck"]["test"])
        assert f"https://localhost:{DEFAULT_PORTS[name]}" in test
        assert "client_tls()" in test
    assert tls["services"]["ui"]["environment"]["EMS_UI_COOKIE_SECURE"] == "true"
