#!/usr/bin/env bash
# Installs Debian's PostgreSQL server, which the session store's PostgreSQL tests use
# (crates/capsule-store/tests: each test runs its own throwaway server with initdb/pg_ctl on a
# loopback port, as the `postgres` user when run as root; nothing is started here). Without
# it those tests print SKIPPED and pass; SQLite is always tested.
set -euo pipefail
if compgen -G "/usr/lib/postgresql/*/bin/initdb" > /dev/null; then
  echo "PostgreSQL server already installed: $(ls -d /usr/lib/postgresql/*/bin | head -1)"
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "run as root (apt-get), or install the Debian package postgresql yourself" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends postgresql > /dev/null
# Debian's package starts a cluster of its own; the tests do not use it.
(command -v pg_ctlcluster > /dev/null && pg_ctlcluster --mode fast "$(ls /usr/lib/postgresql | head -1)" main stop) 2> /dev/null || true
echo "PostgreSQL server installed: $(ls -d /usr/lib/postgresql/*/bin | head -1)"
