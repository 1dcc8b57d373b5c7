# resEMS with docker compose (DESIGN §8): the topology of `ems up`, with PostgreSQL.
#
#   mkdir -m 700 -p secrets
#   python3 -c "import secrets; print(secrets.token_urlsafe(32))" > secrets/api_token
#   python3 -c "import secrets; print(secrets.token_urlsafe(24))" > secrets/db_password
#   chmod 644 secrets/*     # the containers' uid 10001 reads them; the folder keeps others out
#   docker compose up -d --build                      # postgres, the four services, the ui
#   docker compose --profile study run orchestrator   # `ems study --quick` against them
#
# Secrets are files (compose `secrets:`, mounted at /run/secrets/), never environment values:
# the API token (a plain-text token file for EMS_API_TOKEN_FILE, shared/tokens.py: the services
# read it again when it changes) and PostgreSQL's password, from EMS_SECRETS_DIR (default
# ./secrets). TLS: docker-compose.tls.yml
# on top of this file, with the certificates of `ems certs init` (README "Running with
# compose"). Without it the services speak plain HTTP on the stack's private network, which
# binding 0.0.0.0 in a container needs to be allowed explicitly: EMS_ALLOW_PLAINTEXT=true;
# their ports are published on the host's loopback only.
#
# Settings reach the services through the same EMS_* variables `ems up` sets (shared/settings.py);
# inside the stack the ports are shared.settings.DEFAULT_PORTS. They are published on the
# host's loopback only, on EMS_DATASTORE_PORT, EMS_ESTIMATOR_PORT, EMS_TWIN_PORT,
# EMS_CONTROLLER_PORT and EMS_UI_PORT (default: the same ports), so that stacks can run side
# by side.
#
# Without a registry (air-gapped sites): deploy/base-images.sh builds the base images from
# Debian packages; EMS_IMAGE and EMS_POSTGRES_IMAGE name the images to run, e.g.
#   EMS_POSTGRES_IMAGE=localhost/resems-postgres:15 podman-compose up -d
# podman-compose 1.0 (Debian bookworm's) knows no profiles and does not wait for health:
# deploy/compose-smoke.sh shows the podman way (README "Running with compose").

x-ems-env: &ems-env
  EMS_API_TOKEN_FILE: /run/secrets/ems_api_token
  # plain HTTP on 0.0.0.0 inside the container: a private network (docker-compose.tls.yml
  # turns TLS on and this off)
  EMS_ALLOW_PLAINTEXT: "true"
  EMS_DATA_DIR: /data
  EMS_DATASTORE_URL: http://datastore:8701
  EMS_ESTIMATOR_URL: http://estimator:8702
  EMS_TWIN_URL: http://twin:8703
  EMS_CONTROLLER_URL: http://controller:8704

x-ems-service: &ems-service
  image: ${EMS_IMAGE:-resems:latest}
  build:
    context: .
    args:
      BASE_IMAGE: ${EMS_BASE_IMAGE:-python:3.11-slim}
  restart: unless-stopped
  volumes:
    - ems-data:/data
  secrets:
    - ems_api_token

# Health checks are one shell string (compose's CMD-SHELL form), never a list: podman-compose
# 1.0 quotes a CMD list's arguments wrongly, and it merges an override file's list onto this
# file's (docker-compose.tls.yml's test would become a four-item CMD-SHELL it refuses).
x-health: &health
  interval: 5s
  timeout: 3s
  retries: 30
  start_period: 10s

services:
  postgres:
    image: ${EMS_POSTGRES_IMAGE:-postgres:16-alpine}
    restart: unless-stopped
    environment:
      POSTGRES_USER: ems
      POSTGRES_PASSWORD_FILE: /run/secrets/ems_db_password
      POSTGRES_DB: resems
    secrets:
      - ems_db_password
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: 'pg_isready -U ems -d resems'
      <<: *health

  datastore:
    <<: *ems-service
    command: ["serve", "datastore", "--host", "0.0.0.0", "--port", "8701"]
    environment:
      <<: *ems-env
      # the password comes from the same secret file PostgreSQL was initialized with
      EMS_DATABASE_URL: postgresql+psycopg://ems@postgres:5432/resems
      EMS_DATABASE_PASSWORD_FILE: /run/secrets/ems_db_password
    secrets:
      - ems_api_token
      - ems_db_password
    ports:
      - "127.0.0.1:${EMS_DATASTORE_PORT:-8701}:8701"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: 'python -c "import urllib.request; urllib.request.urlopen(''http://127.0.0.1:8701/health'', timeout=3)"'
      <<: *health

  estimator:
    <<: *ems-service
    command: ["serve", "estimator", "--host", "0.0.0.0", "--port", "8702"]
    environment:
      <<: *ems-env
    ports:
      - "127.0.0.1:${EMS_ESTIMATOR_PORT:-8702}:8702"
    depends_on:
      datastore:
        condition: service_healthy
    healthcheck:
      test: 'python -c "import urllib.request; urllib.request.urlopen(''http://127.0.0.1:8702/health'', timeout=3)"'
      <<: *health

  twin:
    <<: *ems-service
    command: ["serve", "twin", "--host", "0.0.0.0", "--port", "8703"]
    environment:
      <<: *ems-env
    ports:
      - "127.0.0.1:${EMS_TWIN_PORT:-8703}:8703"
    depends_on:
      datastore:
        condition: service_healthy
    healthcheck:
      test: 'python -c "import urllib.request; urllib.request.urlopen(''http://127.0.0.1:8703/health'', timeout=3)"'
      <<: *health

  controller:
    <<: *ems-service
    command: ["serve", "controller", "--host", "0.0.0.0", "--port", "8704"]
    environment:
      <<: *ems-env
    ports:
      - "127.0.0.1:${EMS_CONTROLLER_PORT:-8704}:8704"
    depends_on:
      datastore:
        condition: service_healthy
      estimator:
        condition: service_healthy
      twin:
        condition: service_healthy
    healthcheck:
      test: 'python -c "import urllib.request; urllib.request.urlopen(''http://127.0.0.1:8704/health'', timeout=3)"'
      <<: *health

  # the operator's page (services/ui), read-only, behind the same token; the study reports
  # it shows are read from the shared /data volume
  ui:
    <<: *ems-service
    command: ["serve", "ui", "--host", "0.0.0.0", "--port", "8707"]
    environment:
      <<: *ems-env
    ports:
      - "127.0.0.1:${EMS_UI_PORT:-8707}:8707"
    depends_on:
      datastore:
        condition: service_healthy
      estimator:
        condition: service_healthy
      twin:
        condition: service_healthy
      controller:
        condition: service_healthy
    healthcheck:
      test: 'python -c "import urllib.request; urllib.request.urlopen(''http://127.0.0.1:8707/health'', timeout=3)"'
      <<: *health

  orchestrator:
    <<: *ems-service
    profiles: ["study"]
    restart: "no"
    command: ["study", "--quick"]
    environment:
      <<: *ems-env
    depends_on:
      datastore:
        condition: service_healthy
      estimator:
        condition: service_healthy
      twin:
        condition: service_healthy
      controller:
        condition: service_healthy

volumes:
  ems-data:
  pg-data:

secrets:
  ems_api_token:
    file: ${EMS_SECRETS_DIR:-./secrets}/api_token
  ems_db_password:
    file: ${EMS_SECRETS_DIR:-./secrets}/db_password
