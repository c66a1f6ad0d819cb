#!/bin/sh
# Container entrypoint: serve in the foreground. `python -m app serve` brings the database to the latest
# migration first (once per start). Arguments, if any, are passed to it (e.g. --port 9000).
set -eu

exec python -m app serve "$@"
