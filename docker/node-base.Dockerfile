# The npm stage's base where no registry serves node:20-slim: Debian's npm on the Debian base
# that deploy/compose/smoke.sh makes (WEB_BASE of docker/Dockerfile).
ARG BASE=localhost/sar-base:bookworm
FROM ${BASE}
RUN apt-get update \
 && apt-get install -y --no-install-recommends npm \
 && rm -rf /var/lib/apt/lists/*
