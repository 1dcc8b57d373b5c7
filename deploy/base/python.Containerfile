# Debian bookworm's Python 3.11 as a stand-in for python:3.11-slim (deploy/base-images.sh).
# libgomp1 is XGBoost's OpenMP runtime; with it here the resEMS image needs no apt at all.
FROM localhost/resems-debian:bookworm
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv libgomp1 ca-certificates \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin \
    && ln -s /usr/bin/python3 /usr/local/bin/python
ENV LANG=C.UTF-8
CMD ["python3"]
