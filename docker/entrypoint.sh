#!/bin/sh
# Container entrypoint for sar-stack services.
# Sim time is (wall - run.epoch) * run.speed and every process of a run must share the epoch:
# `sar up` hands it to its children; in docker-compose the one-shot `run-epoch` service writes it
# to /data/run/epoch at every `docker compose up`, and each container reads it here (unless
# SAR_RUN__EPOCH is set explicitly).
set -eu
EPOCH_FILE="${SAR_EPOCH_FILE:-/data/run/epoch}"
if [ -z "${SAR_RUN__EPOCH:-}" ] && [ -s "$EPOCH_FILE" ]; then
    SAR_RUN__EPOCH="$(cat "$EPOCH_FILE")"
    export SAR_RUN__EPOCH
fi
exec "$@"
