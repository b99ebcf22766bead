# PostgreSQL for the persistence tests (bash snippet for .ci/run; it exports
# CELLCTL_TEST_POSTGRES_URL). Installs Debian's postgresql if missing, starts a throwaway cluster
# in a temp dir as the "postgres" user (when run as root) on 127.0.0.1:$PGPORT, creates
# role cellctl (password cellctl) and database cellctl_test. fsync stays on (real commit latency).
# The setup runs in a subshell with `set -euo pipefail`, so the caller's shell options are untouched
# and any failure aborts the snippet with a non-zero status.
# A free loopback port unless PGPORT is given: a cluster left over from an earlier run (or
# Debian's own "main" cluster) may hold 5432.
PGPORT="${PGPORT:-$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
CELLCTL_PG_DIR="$(mktemp -d /tmp/cellctl-pg.XXXXXX)"
(
    set -euo pipefail
    if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends postgresql >/dev/null
    fi
    PG_BIN="$(dirname "$(ls -d /usr/lib/postgresql/*/bin/initdb | sort -V | tail -n 1)")"
    # Debian's postinst may have created (and, with an init system, started) cluster "main".
    if command -v pg_lsclusters >/dev/null 2>&1; then
        pg_lsclusters -h | while read -r ver name port status _rest; do
            if [ "$status" = "online" ] && [ "$port" = "$PGPORT" ]; then
                pg_ctlcluster "$ver" "$name" stop || true
            fi
        done
    fi
    run=()
    if [ "$(id -u)" = "0" ]; then
        run=(runuser -u postgres --)   # initdb refuses to run as root
        chown postgres: "$CELLCTL_PG_DIR"
    fi
    "${run[@]}" "$PG_BIN/initdb" -D "$CELLCTL_PG_DIR/data" -U postgres -A trust -E UTF8 \
        --no-locale >/dev/null
    "${run[@]}" "$PG_BIN/pg_ctl" -D "$CELLCTL_PG_DIR/data" -l "$CELLCTL_PG_DIR/server.log" \
        -w -t 60 -o "-c listen_addresses=127.0.0.1 -p $PGPORT -k $CELLCTL_PG_DIR" start
    "${run[@]}" "$PG_BIN/psql" -h 127.0.0.1 -p "$PGPORT" -U postgres -v ON_ERROR_STOP=1 -q \
        -c "CREATE ROLE cellctl LOGIN PASSWORD 'cellctl'" \
        -c "CREATE DATABASE cellctl_test OWNER cellctl"
) || { echo "postgres-ci: could not start PostgreSQL (log: $CELLCTL_PG_DIR/server.log)" >&2; exit 1; }
export CELLCTL_TEST_POSTGRES_URL="postgresql+psycopg://cellctl:cellctl@127.0.0.1:${PGPORT}/cellctl_test"
# To stop it at the end of the run:
#   runuser -u postgres -- /usr/lib/postgresql/*/bin/pg_ctl -D "$CELLCTL_PG_DIR/data" -m fast stop
