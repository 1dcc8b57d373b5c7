# resEMS: one image for every service (DESIGN §8). `docker compose up` runs each service from it
# with `ems serve <name>`; the `orchestrator` profile runs `ems study --quick`.
#
# Build stage: gcc compiles the twin's FMU binary (setup.py) while `pip install .` builds the
# project; the runtime stage gets the finished virtualenv without the compiler.
FROM python:3.11-slim AS build

RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install --upgrade pip setuptools wheel && pip install .

FROM python:3.11-slim AS runtime

# libgomp: XGBoost's OpenMP runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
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
