"""TLS for every service and secrets as files (issue 28 items 3 and 4), with real processes.

* ``ems serve datastore`` over HTTPS with the certificates of ``ems certs init``: the typed
  client verifying with the CA works (by IP and by name), without the CA or with another
  CA it fails with a message saying so, plain HTTP to the TLS port fails; httpx with the same
  settings works.
* A server that requires client certificates refuses a client without one (or with one of
  another CA) and serves one with the CA's.
* Every service refuses a non-loopback bind without TLS: exit 2, one line — ``ems serve``
  with ``--host`` or ``EMS_<SERVICE>_HOST``, and ``ems up``.
* ``ems up`` with TLS settings: every service on https (real datastore and estimator, which
  reads the datastore over https with a client certificate), the supervisor's probes and
  ``ems status`` verify; no service process has the token in its environment (it has the
  token file's path), the datastore reads its database URL from a file under ``secrets/``.
"""

from __future__ import annotations

import os
import ssl
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import psutil
import pytest

from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc
from services.orchestrator.stack.certs import CertFiles, init_certs
from shared.clients.base import ServiceClient
from shared.clients.datastore import DatastoreClient
from shared.errors import Unavailable
from shared.tls import ClientTls
from shared.tokens import read_token_file

HERE = Path(__file__).parent
TOKEN = "t0ken-from-a-file-" + "x" * 20
pytestmark = [pytest.mark.timeout(300)]
START_TIMEOUT_S = 120.0


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> CertFiles:
    return init_certs(tmp_path_factory.mktemp("tls") / "certs")


@pytest.fixture(scope="module")
def other_certs(tmp_path_factory: pytest.TempPathFactory) -> CertFiles:
    """A second, unrelated CA and its certificates."""
    return init_certs(tmp_path_factory.mktemp("tls-other") / "certs")


def _base_env(tmp: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMS_")}
    token_file = tmp / "token"
    token_file.write_text(TOKEN + "\n")
    token_file.chmod(0o600)
    # reads on loopback without a token, so the readiness probes need none (issue 28)
    return {**env, "EMS_DATA_DIR": str(tmp / "var"), "EMS_API_TOKEN_FILE": str(token_file),
            "EMS_ALLOW_ANONYMOUS_READS": "true"}


def _serve(service: str, port: int, env: dict[str, str], log: Path,
           *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "serve", service, "--port", str(port),
         "--log-level", "warning", *args],
        env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)


def _wait_ready(client: ServiceClient, popen: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if popen.poll() is not None:
            raise AssertionError(f"the service exited: {log.read_text()}")
        if client.is_ready():
            return
        time.sleep(0.2)
    raise AssertionError(f"not ready: {log.read_text()}")


def _stop(popen: subprocess.Popen[bytes]) -> None:
    popen.terminate()
    try:
        popen.wait(timeout=20)
    except subprocess.TimeoutExpired:
        popen.kill()
        popen.wait()


@pytest.fixture(scope="module")
def tls_datastore(certs: CertFiles, tmp_path_factory: pytest.TempPathFactory
                  ) -> Iterator[str]:
    """``ems serve datastore`` on HTTPS (no client certificate asked); its https URL."""
    tmp = tmp_path_factory.mktemp("tls-ds")
    port = proc.free_ports(1)[0]
    cert, key = certs.servers["datastore"]
    env = {**_base_env(tmp), "EMS_TLS_CERT_FILE": str(cert), "EMS_TLS_KEY_FILE": str(key)}
    log = tmp / "datastore.log"
    popen = _serve("datastore", port, env, log)
    url = f"https://127.0.0.1:{port}"
    try:
        with ServiceClient(url, tls=ClientTls(ca_file=certs.ca_cert)) as client:
            _wait_ready(client, popen, log)
        yield url
    finally:
        _stop(popen)


def test_a_client_verifying_with_the_ca_is_served(tls_datastore: str, certs: CertFiles
                                                  ) -> None:
    tls = ClientTls(ca_file=certs.ca_cert)
    with DatastoreClient(tls_datastore, token=TOKEN, tls=tls) as client:
        assert client.health()["service"] == "datastore"
        assert client.list_runs() == []
    # by name too: the certificate names localhost
    by_name = tls_datastore.replace("127.0.0.1", "localhost")
    with DatastoreClient(by_name, tls=tls) as client:
        assert client.list_runs() == []
    # httpx (the other client path) with the same settings
    r = httpx.get(f"{tls_datastore}/health", verify=tls.ssl_context(), timeout=30)
    assert r.status_code == 200 and r.json()["service"] == "datastore"


def test_a_client_without_the_ca_fails_clearly(tls_datastore: str, other_certs: CertFiles
                                               ) -> None:
    with DatastoreClient(tls_datastore) as client, \
            pytest.raises(Unavailable) as exc:
        client.list_runs()
    msg = str(exc.value.detail)
    assert "certificate verify failed" in msg and "EMS_TLS_CA_FILE unset" in msg
    with DatastoreClient(tls_datastore, tls=ClientTls(ca_file=other_certs.ca_cert)) as client, \
            pytest.raises(Unavailable) as exc:
        client.list_runs()
    assert "certificate verify failed" in str(exc.value.detail)
    assert str(other_certs.ca_cert) in str(exc.value.detail)
    with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
        httpx.get(f"{tls_datastore}/health", timeout=30)


def test_plain_http_to_the_tls_port_fails(tls_datastore: str) -> None:
    plain = tls_datastore.replace("https://", "http://")
    with DatastoreClient(plain) as client, pytest.raises(Unavailable, match="unreachable"):
        client.list_runs()


def test_the_certificate_must_name_the_host(certs: CertFiles, tmp_path: Path) -> None:
    """A certificate for another name is refused by the host-name check (the estimator's
    certificate does not name "datastore", so a datastore serving it is not "datastore")."""
    port = proc.free_ports(1)[0]
    cert, key = certs.servers["estimator"]
    env = {**_base_env(tmp_path), "EMS_TLS_CERT_FILE": str(cert), "EMS_TLS_KEY_FILE": str(key)}
    log = tmp_path / "ds.log"
    popen = _serve("datastore", port, env, log, "--host", "127.0.0.2")
    tls = ClientTls(ca_file=certs.ca_cert)
    try:
        # 127.0.0.2 is loopback (no refusal) but not in the certificate
        with ServiceClient(f"https://127.0.0.2:{port}", tls=tls) as client:
            deadline = time.monotonic() + START_TIMEOUT_S
            while True:
                assert popen.poll() is None, log.read_text()
                assert time.monotonic() < deadline, f"no host-name refusal: {log.read_text()}"
                try:
                    client.request("GET", "/health")
                except Unavailable as exc:
                    if "certificate verify failed" in str(exc.detail):  # else: not up yet
                        assert "IP address mismatch" in str(exc.detail)
                        break
                else:
                    raise AssertionError("served with a certificate that does not name it")
                time.sleep(0.2)
    finally:
        _stop(popen)


def test_client_certificates_required(certs: CertFiles, other_certs: CertFiles,
                                      tmp_path: Path) -> None:
    port = proc.free_ports(1)[0]
    cert, key = certs.servers["datastore"]
    env = {**_base_env(tmp_path), "EMS_TLS_CERT_FILE": str(cert), "EMS_TLS_KEY_FILE": str(key),
           "EMS_TLS_CA_FILE": str(certs.ca_cert), "EMS_TLS_REQUIRE_CLIENT_CERT": "true"}
    log = tmp_path / "ds.log"
    popen = _serve("datastore", port, env, log)
    url = f"https://127.0.0.1:{port}"
    mine = ClientTls(ca_file=certs.ca_cert, cert_file=certs.client[0], key_file=certs.client[1])
    try:
        with DatastoreClient(url, tls=mine, token=TOKEN) as client:
            _wait_ready(client, popen, log)
            assert client.list_runs() == []
        for tls in (ClientTls(ca_file=certs.ca_cert),                 # no certificate
                    ClientTls(ca_file=certs.ca_cert, cert_file=other_certs.client[0],
                              key_file=other_certs.client[1])):      # another CA's
            with DatastoreClient(url, tls=tls) as client, pytest.raises(Unavailable):
                client.list_runs()
        # httpx likewise
        assert httpx.get(f"{url}/health", verify=mine.ssl_context(), timeout=30
                         ).status_code == 200
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{url}/health", verify=ClientTls(ca_file=certs.ca_cert).ssl_context(),
                      timeout=30)
    finally:
        _stop(popen)


# --- the refusal -------------------------------------------------------------------------

SERVICES = (*proc.SERVICE_ORDER, proc.UI_SERVICE, "gateway")


@pytest.mark.parametrize("how", ["option", "env"])
@pytest.mark.parametrize("service", SERVICES)
def test_every_service_refuses_a_plaintext_bind_beyond_loopback(service: str, how: str,
                                                                tmp_path: Path) -> None:
    env = _base_env(tmp_path)
    args = ["--host", "0.0.0.0"] if how == "option" else []
    if how == "env":
        env[f"EMS_{service.upper()}_HOST"] = "0.0.0.0"
    port = str(proc.free_ports(1)[0])
    res = subprocess.run([sys.executable, "-m", "services.cli", "serve", service,
                          "--port", port, *args], env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2, res.stderr + res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "refuses to bind 0.0.0.0 (not loopback) without TLS" in lines[0]
    assert "EMS_TLS_CERT_FILE" in lines[0] and "EMS_ALLOW_PLAINTEXT" in lines[0]


def test_a_settings_error_is_one_line_too(tmp_path: Path, certs: CertFiles) -> None:
    url_file = tmp_path / "db-url"
    url_file.write_text("sqlite:///x.db\n")
    env = {**_base_env(tmp_path), "EMS_DATABASE_URL": "sqlite:///y.db",
           "EMS_DATABASE_URL_FILE": str(url_file)}
    res = subprocess.run([sys.executable, "-m", "services.cli", "serve", "datastore",
                          "--port", str(proc.free_ports(1)[0])], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].endswith("error: Invalid value: both EMS_DATABASE_URL and "
                             "EMS_DATABASE_URL_FILE are set: give one of them")
    # a token file that is not there: refused before uvicorn starts, one line
    env = {**_base_env(tmp_path), "EMS_API_TOKEN_FILE": str(tmp_path / "no-token")}
    res = subprocess.run([sys.executable, "-m", "services.cli", "serve", "twin", "--port",
                          str(proc.free_ports(1)[0])], env=env, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip() == (f"error: twin does not start: no token file at "
                                  f"{tmp_path / 'no-token'}")
    env = {**_base_env(tmp_path), "EMS_TLS_CERT_FILE": str(certs.servers["twin"][0])}
    res = subprocess.run([sys.executable, "-m", "services.cli", "serve", "twin", "--port",
                          str(proc.free_ports(1)[0])], env=env, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip() == ("error: twin does not start: TLS needs both "
                                  "EMS_TLS_CERT_FILE and EMS_TLS_KEY_FILE (PEM)")


@pytest.mark.parametrize("env_host", [None, "twin"])
def test_ems_up_refuses_a_plaintext_bind_beyond_loopback(tmp_path: Path,
                                                         env_host: str | None) -> None:
    env = _base_env(tmp_path)
    args = ["--host", "0.0.0.0"] if env_host is None else []
    if env_host is not None:
        env[f"EMS_{env_host.upper()}_HOST"] = "0.0.0.0"
    env["EMS_PORT_OFFSET"] = "1700"
    res = subprocess.run([sys.executable, "-m", "services.cli", "up", "--data-dir",
                          str(tmp_path / "var"), *args], env=env, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert f"{env_host or 'datastore'} refuses to bind 0.0.0.0 (not loopback) without TLS" \
        in lines[0]
    assert not (tmp_path / "var" / proc.STATE_FILE_NAME).exists()   # nothing started


# --- ems up with TLS -----------------------------------------------------------------------


def _environ(p: psutil.Process) -> bytes:
    return Path(f"/proc/{p.pid}/environ").read_bytes()


def test_ems_up_with_tls_and_the_token_out_of_the_environment(
        certs: CertFiles, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Real datastore and estimator under the supervisor, TLS with client certificates: the
    estimator's /ready reads the datastore over https. The shell's token is the stack's, and
    it is in no service process's environment."""
    shell_token = "shell-token-" + "y" * 24
    monkeypatch.setenv("EMS_API_TOKEN", shell_token)
    cert, key = certs.servers["datastore"]
    settings = OrchestratorSettings(
        data_dir=tmp_path / "var", ready_timeout_s=START_TIMEOUT_S, stop_timeout_s=10,
        tls_cert_file=cert, tls_key_file=key, tls_ca_file=certs.ca_cert,
        tls_client_cert_file=certs.client[0], tls_client_key_file=certs.client[1],
        tls_require_client_cert=True)
    assert settings.api_token == shell_token
    ports = proc.free_ports(2)
    specs = [proc.ServiceSpec.default("datastore", ports[0]),
             proc.ServiceSpec.default("estimator", ports[1])]
    handles = proc.start_services(settings, specs=specs)
    try:
        assert handles.api_token == shell_token
        for name, port in zip(("datastore", "estimator"), ports, strict=True):
            assert handles.url(name) == f"https://127.0.0.1:{port}"
        # another shell without any TLS setting: the state file says how to verify
        again = proc.load_handles(tmp_path / "var")
        assert again is not None and again.client_tls is not None
        rows = proc.service_status(again)
        assert all(r.healthy and r.ready for r in rows), rows
        env = again.environment()
        assert env["EMS_TLS_CA_FILE"] == str(certs.ca_cert)
        assert env["EMS_DATASTORE_URL"].startswith("https://")
        # the stack's clients: with the client certificate in, without it out
        tls = again.client_tls
        with DatastoreClient(handles.url("datastore"), token=handles.api_token,
                             tls=tls) as client:
            assert client.list_runs() == []
        with DatastoreClient(handles.url("datastore"),
                             tls=ClientTls(ca_file=certs.ca_cert)) as client, \
                pytest.raises(Unavailable):
            client.list_runs()
        # no secret in any service process's environment; the files are the user's alone:
        # the token in the data directory's token file (shared.tokens), the database URL
        # under secrets/
        files = proc.secret_files(handles.state_file)
        assert set(files) == {"database_url"}
        assert handles.token_file == tmp_path / "var" / proc.TOKEN_FILE_NAME
        for path in (*files.values(), handles.token_file):
            assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(files["database_url"].parent.stat().st_mode) == 0o700
        assert files["database_url"].read_text() == handles.database_url
        assert read_token_file(handles.token_file).current == shell_token
        for name in ("datastore", "estimator"):
            master = handles.services[name].process()
            assert master is not None
            for p in (master, *master.children(recursive=True)):
                environ = _environ(p)
                assert shell_token.encode() not in environ, name
                assert b"\0EMS_API_TOKEN=" not in b"\0" + environ
                assert f"EMS_API_TOKEN_FILE={handles.token_file}".encode() in environ
                assert handles.database_url.encode() not in environ
        ds_env = _environ(handles.services["datastore"].process())
        assert f"EMS_DATABASE_URL_FILE={files['database_url']}".encode() in ds_env
        # the token from the file guards the writes of the served datastore
        r = httpx.post(f"{handles.url('datastore')}/runs", json={},
                       verify=tls.ssl_context(), timeout=30)
        assert r.status_code == 401
    finally:
        proc.stop_services(proc.load_handles(tmp_path / "var") or handles, timeout_s=10)
    assert not any(p.exists() for p in proc.secret_files(handles.state_file).values())
    assert handles.token_file.exists()   # the data directory's token outlives the stack


def test_the_ca_file_verifies_with_the_stdlib(certs: CertFiles) -> None:
    """The client context is a verifying one: hostname checked, certificate required."""
    ctx = ClientTls(ca_file=certs.ca_cert).ssl_context()
    assert ctx.check_hostname and ctx.verify_mode == ssl.CERT_REQUIRED
