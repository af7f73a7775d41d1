#!/usr/bin/env bash
# Start a throwaway PostgreSQL server on loopback and print its SQLAlchemy URL.
# Usage: eval "$(.ci/postgres.sh start [PORT])"  ...  .ci/postgres.sh stop
set -euo pipefail
PGBIN=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)
STATE=${PROPCOMM_PG_DIR:-/tmp/propcomm-pg}
case "${1:-start}" in
start)
  PORT=${2:-55432}
  if [ -f "$STATE/data/postmaster.pid" ]; then
    echo "export PROPCOMM_TEST_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:$(cat "$STATE/port")/postgres"
    exit 0
  fi
  rm -rf "$STATE"; mkdir -p "$STATE"; echo "$PORT" > "$STATE/port"
  chown -R postgres:postgres "$STATE" 2>/dev/null || true
  as_pg() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi; }
  as_pg "$PGBIN/initdb" -D "$STATE/data" -A trust -U postgres >"$STATE/initdb.log" 2>&1
  as_pg "$PGBIN/pg_ctl" -D "$STATE/data" -l "$STATE/server.log" -w \
    -o "-p $PORT -k $STATE -c listen_addresses=127.0.0.1 -c max_connections=300 -c fsync=on" start >&2
  echo "export PROPCOMM_TEST_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:$PORT/postgres"
  ;;
stop)
  if [ -d "$STATE/data" ]; then
    if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$PGBIN/pg_ctl" -D "$STATE/data" -m fast stop >&2 || true
    else "$PGBIN/pg_ctl" -D "$STATE/data" -m fast stop >&2 || true; fi
  fi
  ;;
esac
