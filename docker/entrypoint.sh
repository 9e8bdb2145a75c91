#!/bin/sh
# MapDream images' entrypoint: read secrets given as files, then run the command unchanged.
# MAPDREAM_ADMIN_TOKEN_FILE=/run/secrets/admin_token (a compose or swarm secret) becomes
# MAPDREAM_ADMIN_TOKEN, the variable mapdream-server and mapdream-trainer read, so the
# token never has to sit in the container's environment definition.
set -eu
if [ -n "${MAPDREAM_ADMIN_TOKEN_FILE:-}" ]; then
  if [ ! -r "$MAPDREAM_ADMIN_TOKEN_FILE" ]; then
    echo "mapdream-entrypoint: MAPDREAM_ADMIN_TOKEN_FILE=$MAPDREAM_ADMIN_TOKEN_FILE is not readable" >&2
    exit 1
  fi
  MAPDREAM_ADMIN_TOKEN="$(cat "$MAPDREAM_ADMIN_TOKEN_FILE")"
  export MAPDREAM_ADMIN_TOKEN
  unset MAPDREAM_ADMIN_TOKEN_FILE
fi
exec "$@"
