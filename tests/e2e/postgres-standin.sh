#!/bin/sh
# The postgres image's job, for tests/e2e/compose.replicas-standin.yaml: on first start, a UTF8 cluster
# in /var/lib/postgresql/data (as the postgres image makes it) with the superuser POSTGRES_USER (password
# POSTGRES_PASSWORD, scram-sha-256 over TCP) and the database POSTGRES_DB; then the server in the
# foreground on every interface, port 5432.
set -eu
D=/var/lib/postgresql/data
B=/usr/lib/postgresql/15/bin
mkdir -p "$D"
chown postgres:postgres "$D"
chmod 700 "$D"
if [ ! -s "$D/PG_VERSION" ]; then
  pw=$(mktemp)
  printf '%s\n' "$POSTGRES_PASSWORD" > "$pw"
  chown postgres "$pw"
  runuser -u postgres -- "$B/initdb" -D "$D" -U "$POSTGRES_USER" --pwfile="$pw" --encoding=UTF8 --locale=C \
    --auth-local=trust --auth-host=scram-sha-256 >/dev/null
  rm -f "$pw"
  echo "host all all all scram-sha-256" >> "$D/pg_hba.conf"
  runuser -u postgres -- "$B/pg_ctl" -D "$D" -w -s -o "-c listen_addresses='' -c unix_socket_directories=/tmp" start
  runuser -u postgres -- "$B/psql" -h /tmp -U "$POSTGRES_USER" -d postgres -q -c "CREATE DATABASE \"$POSTGRES_DB\""
  runuser -u postgres -- "$B/pg_ctl" -D "$D" -w -s stop
fi
echo "postgres stand-in up"
exec runuser -u postgres -- "$B/postgres" -D "$D" -c listen_addresses='*' -c unix_socket_directories=/tmp
