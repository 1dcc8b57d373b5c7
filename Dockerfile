# resEMS: one image for every service (DESIGN §8). `docker compose up` runs each service from it
# with `ems serve <name>`; the `orchestrator` profile runs `ems study --quick`.
#
# Build arguments (deploy/build-image.sh sets them; README "Running with compose"):
#   BASE_IMAGE  python:3.11-slim where a registry is reachable; without one the Debian-built
#               localhost/resems-python:3.11 of deploy/base-images.sh
#   OFFLINE=1   install from deploy/wheelhouse/ (deploy/wheelhouse.sh) with no package index
#   PIP_CERT    a CA bundle for pip inside the build (a TLS-inspecting proxy); mount it into
#               the build, e.g. podman build -v /etc/ssl/certs/ca-certificates.crt:/run/ca.crt:ro
#
# Build stage: gcc compiles the twin's FMU binary (setup.py) while `pip install .` builds the
# project; the runtime stage gets the finished virtualenv without the compiler. The project's
# dependencies are a layer of their own, so a change of the sources reinstalls only resEMS.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ARG OFFLINE=0
ARG PIP_CERT=

# gcc only where the project is compiled here (the wheelhouse's resems wheel is compiled)
RUN if [ "$OFFLINE" != 1 ] && ! command -v gcc >/dev/null; then \
      apt-get update \
      && apt-get install -y --no-install-recommends gcc libc6-dev \
      && rm -rf /var/lib/apt/lists/*; \
    fi

ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
COPY pyproject.toml ./
# the dependencies of pyproject.toml, before the sources are copied (a cached layer)
RUN [ -n "$PIP_CERT" ] || unset PIP_CERT; \
    if [ "$OFFLINE" != 1 ]; then \
      python3 -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); \
print('\n'.join(d['project']['dependencies'] + d['build-system']['requires']))" > deps.txt \
      && pip install --upgrade pip setuptools wheel \
      && pip install -r deps.txt; \
    fi
COPY setup.py README.md ./
COPY shared ./shared
COPY services ./services
COPY deploy/wheelhouse ./wheelhouse
RUN [ -n "$PIP_CERT" ] || unset PIP_CERT; \
    if [ "$OFFLINE" = 1 ]; then \
      pip install --no-index --find-links ./wheelhouse resems; \
    else \
      pip install --no-build-isolation .; \
    fi \
    && pip uninstall --yes --quiet nvidia-nccl-cu12 cmake \
    && ems --help >/dev/null
# ^ not needed at run time, 0.5 GB: xgboost's NCCL (multi-GPU training only; loaded on demand)
#   and fmpy's cmake (compiles FMUs from their sources; the twin's is compiled by setup.py)

FROM ${BASE_IMAGE} AS runtime

# libgomp: XGBoost's OpenMP runtime (in the Debian-built base already: no apt offline)
RUN if ! ldconfig -p | grep -q 'libgomp\.so\.1'; then \
      apt-get update \
      && apt-get install -y --no-install-recommends libgomp1 \
      && rm -rf /var/lib/apt/lists/*; \
    fi \
    && useradd --create-home --uid 10001 ems \
    && mkdir /data && chown ems:ems /data

COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 EMS_DATA_DIR=/data

USER ems
WORKDIR /home/ems
VOLUME ["/data"]
# datastore, estimator, twin, controller (shared.settings.DEFAULT_PORTS)
EXPOSE 8701 8702 8703 8704

ENTRYPOINT ["ems"]
CMD ["--help"]
