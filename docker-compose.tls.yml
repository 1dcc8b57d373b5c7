# TLS for the compose stack, on top of docker-compose.yml (issue 28):
#
#   ems certs init --dir certs                 # a local CA, one certificate per service
#   EMS_TLS_DIR=$PWD/certs docker compose -f docker-compose.yml -f docker-compose.tls.yml up -d
#
# Every service serves HTTPS with its own certificate (SAN: its service name, localhost,
# 127.0.0.1), every client verifies with the CA and shows the client certificate, and the
# URLs between them are https://. EMS_TLS_REQUIRE_CLIENT_CERT=true (on the host, before `up`)
# makes the servers refuse clients without a certificate the CA signed. The certificates
# directory is mounted read-only at /certs; its keys must be readable by the containers'
# uid 10001 (e.g. `chown -R 10001 certs`; rootless podman: `podman unshare chown -R 10001
# certs`). Plain HTTP is no longer allowed (EMS_ALLOW_PLAINTEXT=false). The health checks
# ask /health over HTTPS with the typed client and the same settings.

x-tls-env: &tls-env
  EMS_ALLOW_PLAINTEXT: "false"
  EMS_TLS_CA_FILE: /certs/ca.crt
  EMS_TLS_CLIENT_CERT_FILE: /certs/client.crt
  EMS_TLS_CLIENT_KEY_FILE: /certs/client.key
  EMS_TLS_REQUIRE_CLIENT_CERT: ${EMS_TLS_REQUIRE_CLIENT_CERT:-false}
  EMS_DATASTORE_URL: https://datastore:8701
  EMS_ESTIMATOR_URL: https://estimator:8702
  EMS_TWIN_URL: https://twin:8703
  EMS_CONTROLLER_URL: https://controller:8704

x-tls-volumes: &tls-volumes
  - ems-data:/data
  - ${EMS_TLS_DIR:?set EMS_TLS_DIR to the directory of `ems certs init`}:/certs:ro

services:
  datastore:
    environment:
      <<: *tls-env
      EMS_TLS_CERT_FILE: /certs/datastore.crt
      EMS_TLS_KEY_FILE: /certs/datastore.key
    volumes: *tls-volumes
    healthcheck:
      test: 'python -c "from shared.clients.base import ServiceClient as C; from shared.settings import ServiceSettings as S; C(''https://localhost:8701'', tls=S().client_tls(), timeout_s=3).health()"'

  estimator:
    environment:
      <<: *tls-env
      EMS_TLS_CERT_FILE: /certs/estimator.crt
      EMS_TLS_KEY_FILE: /certs/estimator.key
    volumes: *tls-volumes
    healthcheck:
      test: 'python -c "from shared.clients.base import ServiceClient as C; from shared.settings import ServiceSettings as S; C(''https://localhost:8702'', tls=S().client_tls(), timeout_s=3).health()"'

  twin:
    environment:
      <<: *tls-env
      EMS_TLS_CERT_FILE: /certs/twin.crt
      EMS_TLS_KEY_FILE: /certs/twin.key
    volumes: *tls-volumes
    healthcheck:
      test: 'python -c "from shared.clients.base import ServiceClient as C; from shared.settings import ServiceSettings as S; C(''https://localhost:8703'', tls=S().client_tls(), timeout_s=3).health()"'

  controller:
    environment:
      <<: *tls-env
      EMS_TLS_CERT_FILE: /certs/controller.crt
      EMS_TLS_KEY_FILE: /certs/controller.key
    volumes: *tls-volumes
    healthcheck:
      test: 'python -c "from shared.clients.base import ServiceClient as C; from shared.settings import ServiceSettings as S; C(''https://localhost:8704'', tls=S().client_tls(), timeout_s=3).health()"'

  ui:
    environment:
      <<: *tls-env
      EMS_TLS_CERT_FILE: /certs/ui.crt
      EMS_TLS_KEY_FILE: /certs/ui.key
      EMS_UI_COOKIE_SECURE: "true"
    volumes: *tls-volumes
    healthcheck:
      test: 'python -c "from shared.clients.base import ServiceClient as C; from shared.settings import ServiceSettings as S; C(''https://localhost:8707'', tls=S().client_tls(), timeout_s=3).health()"'

  orchestrator:
    environment:
      <<: *tls-env
    volumes: *tls-volumes
