#!/usr/bin/env bash
# Start a throwaway PostgreSQL server on loopback and print its SQLAlchemy URL.
# Usage: eval "$(.ci/postgres.sh start [PORT])"  ...  .ci/postgres.sh stop
set -euo pipefail
PGBIN=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)
if [ -z "$PGBIN" ]; then
  echo "postgres.sh: no PostgreSQL server under /usr/lib/postgresql (apt-get install postgresql)" >&2
  exit 1
fi
STATE=${PROPCOMM_PG_DIR:-/tmp/propcomm-pg}
as_pg() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi; }
url() { echo "export PROPCOMM_TEST_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:$1/postgres"; }
case "${1:-start}" in
start)
  PORT=${2:-55432}
  # Reuse a server only if it really answers: a machine can keep /tmp (and a stale
  # postmaster.pid) after the processes that owned it are gone.
  if [ -f "$STATE/port" ] && [ "$(cat "$STATE/port")" = "$PORT" ] \
     && "$PGBIN/pg_isready" -q -h 127.0.0.1 -p "$PORT" -U postgres 2>/dev/null; then
    url "$PORT"
    exit 0
  fi
  rm -rf "$STATE"; mkdir -p "$STATE"; echo "$PORT" > "$STATE/port"
  chown -R postgres:postgres "$STATE" 2>/dev/null || true
  as_pg "$PGBIN/initdb" -D "$STATE/data" -A trust -U postgres >"$STATE/initdb.log" 2>&1
  as_pg "$PGBIN/pg_ctl" -D "$STATE/data" -l "$STATE/server.log" -w \
    -o "-p $PORT -k $STATE -c listen_addresses=127.0.0.1 -c max_connections=300 -c fsync=on" start >&2
  if ! "$PGBIN/pg_isready" -q -h 127.0.0.1 -p "$PORT" -U postgres; then
    echo "postgres.sh: server did not answer on port $PORT; see $STATE/server.log" >&2
    exit 1
  fi
  url "$PORT"
  ;;
stop)
  if [ -d "$STATE/data" ]; then
    as_pg "$PGBIN/pg_ctl" -D "$STATE/data" -m fast stop >&2 || true
  fi
  rm -rf "$STATE"
  ;;
esac
