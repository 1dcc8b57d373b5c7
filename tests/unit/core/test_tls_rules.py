"""The TLS rules of every service (``shared/tls.py``): which binds need TLS, which settings
make a server, and the gateway's older setting names as aliases."""

from __future__ import annotations

import ssl
from pathlib import Path

import pytest

from services.gateway.security import GatewaySecurityError, server_tls
from services.gateway.settings import GatewaySettings
from services.orchestrator.stack.certs import CertFiles, init_certs
from shared.settings import ServiceSettings
from shared.tls import (
    ClientTls,
    PlaintextBindRefused,
    ServerTls,
    TlsConfigError,
    check_bind,
    is_loopback,
)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> CertFiles:
    return init_certs(tmp_path_factory.mktemp("tls") / "certs")


@pytest.mark.parametrize("host", ["127.0.0.1", "127.8.9.10", "::1", "[::1]", "localhost"])
def test_loopback_binds_need_no_tls(host: str) -> None:
    assert is_loopback(host)
    assert check_bind("twin", host, None) is None


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "10.0.0.5", "192.168.1.2", "ems.example"])
def test_other_binds_need_tls_or_the_explicit_opt_out(host: str, certs: CertFiles) -> None:
    assert not is_loopback(host)
    with pytest.raises(PlaintextBindRefused, match=f"twin refuses to bind {host} "):
        check_bind("twin", host, None)
    tls = ServerTls.of(*certs.servers["twin"])
    assert check_bind("twin", host, tls) is None
    warning = check_bind("twin", host, None, allow_plaintext=True)
    assert warning is not None and "EMS_ALLOW_PLAINTEXT=true" in warning


def test_a_server_from_the_settings(certs: CertFiles, tmp_path: Path) -> None:
    cert, key = certs.servers["datastore"]
    assert ServiceSettings().server_tls() is None
    s = ServiceSettings(tls_cert_file=cert, tls_key_file=key, tls_ca_file=certs.ca_cert,
                        tls_require_client_cert=True)
    tls = s.server_tls()
    assert tls is not None and tls.context().verify_mode == ssl.CERT_REQUIRED
    assert tls.uvicorn_kwargs() == {"ssl_certfile": str(cert), "ssl_keyfile": str(key),
                                    "ssl_ca_certs": str(certs.ca_cert),
                                    "ssl_cert_reqs": int(ssl.CERT_REQUIRED)}
    assert tls.uvicorn_args() == ["--ssl-certfile", str(cert), "--ssl-keyfile", str(key),
                                  "--ssl-ca-certs", str(certs.ca_cert), "--ssl-cert-reqs", "2"]
    cases = [
        ({"tls_cert_file": cert}, "needs both EMS_TLS_CERT_FILE and EMS_TLS_KEY_FILE"),
        ({"tls_cert_file": cert, "tls_key_file": tmp_path / "no.key"},
         "EMS_TLS_KEY_FILE=.*: no such file"),
        ({"tls_cert_file": cert, "tls_key_file": certs.servers["twin"][1]}, "do not load"),
        ({"tls_cert_file": cert, "tls_key_file": key, "tls_require_client_cert": True},
         "needs EMS_TLS_CA_FILE"),
        ({"tls_require_client_cert": True}, "needs a TLS server"),
    ]
    for kw, message in cases:
        with pytest.raises(TlsConfigError, match=message):
            ServiceSettings(**kw).server_tls()   # type: ignore[arg-type]


def test_a_client_from_the_settings(certs: CertFiles, tmp_path: Path) -> None:
    assert ServiceSettings().client_tls() == ClientTls()
    assert ClientTls().urllib3_kwargs() == {"cert_reqs": "CERT_REQUIRED"}
    s = ServiceSettings(tls_ca_file=certs.ca_cert, tls_client_cert_file=certs.client[0],
                        tls_client_key_file=certs.client[1])
    assert s.client_tls().urllib3_kwargs() == {
        "cert_reqs": "CERT_REQUIRED", "ca_certs": str(certs.ca_cert),
        "cert_file": str(certs.client[0]), "key_file": str(certs.client[1])}
    with pytest.raises(TlsConfigError, match=r"EMS_TLS_CA_FILE=.*: no such file"):
        ServiceSettings(tls_ca_file=tmp_path / "none.crt").client_tls()
    with pytest.raises(TlsConfigError, match="needs both EMS_TLS_CLIENT_CERT_FILE"):
        ServiceSettings(tls_client_cert_file=certs.client[0]).client_tls()


def test_the_gateways_own_names_still_work_and_win(certs: CertFiles) -> None:
    gw_cert, gw_key = certs.servers["gateway"]
    ds_cert, ds_key = certs.servers["datastore"]
    tls = server_tls(GatewaySettings(gateway_tls_cert_file=gw_cert, gateway_tls_key_file=gw_key))
    assert tls is not None and tls.cert_file == gw_cert
    tls = server_tls(GatewaySettings(tls_cert_file=ds_cert, tls_key_file=ds_key))
    assert tls is not None and tls.cert_file == ds_cert
    tls = server_tls(GatewaySettings(gateway_tls_cert_file=gw_cert, gateway_tls_key_file=gw_key,
                                     tls_cert_file=ds_cert, tls_key_file=ds_key))
    assert tls is not None and tls.cert_file == gw_cert
    with pytest.raises(GatewaySecurityError, match="EMS_GATEWAY_TLS_CERT_FILE and "
                                                   "EMS_GATEWAY_TLS_KEY_FILE"):
        server_tls(GatewaySettings(gateway_tls_cert_file=gw_cert))
