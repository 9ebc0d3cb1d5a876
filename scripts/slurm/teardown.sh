#!/usr/bin/env bash
# Stop the daemons that scripts/slurm/setup-single-node.sh started (each by the id in its pid
# file), in reverse order. Packages, configuration, the database and the accounting records stay,
# so the next setup is quick.
set -uo pipefail

stop() {  # stop NAME PIDFILE
  [ -s "$2" ] || return 0
  local pid; pid=$(cat "$2")
  kill -0 "$pid" 2>/dev/null || { rm -f "$2"; return 0; }
  echo "[slurm-teardown] stopping $1 ($pid)" >&2
  kill "$pid"
  for _ in $(seq 60); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.5; done
  echo "[slurm-teardown] $1 ($pid) still running after 30 s" >&2; return 1
}
rc=0
stop slurmd    /run/slurm/slurmd.pid    || rc=1
stop slurmctld /run/slurm/slurmctld.pid || rc=1
stop slurmdbd  /run/slurm/slurmdbd.pid  || rc=1
if command -v mysqladmin >/dev/null && mysqladmin ping >/dev/null 2>&1; then
  echo "[slurm-teardown] stopping mariadb" >&2
  mysqladmin shutdown || rc=1
fi
stop munged    /run/munge/munged.pid    || rc=1
exit $rc
