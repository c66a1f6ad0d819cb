#!/bin/sh
# Container entrypoint: bring the database to the latest migration, then serve in the foreground.
# Arguments, if any, are passed to `python -m app serve` (e.g. --port 9000).
set -eu

python -m app migrate
exec python -m app serve "$@"
