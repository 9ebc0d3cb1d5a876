#!/usr/bin/env bash
# Stand up a real single-node SLURM cluster on this machine (Debian 12, root, no init system):
# munge, MariaDB + slurmdbd (accounting, which `sacct` and so the Snakemake SLURM executor need),
# slurmctld and slurmd, all started by hand. Idempotent: packages, config files, database,
# cluster/account registration and daemons are each only set up when missing or changed.
#
#   bash scripts/slurm/setup-single-node.sh      # then: sinfo, sbatch, sacct ...
#   bash scripts/slurm/teardown.sh               # stops the daemons again
#
# Settings (environment): SLURM_CLUSTER (insar), SLURM_PARTITION (main), SLURM_ACCOUNT (insar),
# the account the current user is added to. Logs: /var/log/slurm/. See docs/slurm.md.
set -euo pipefail

CLUSTER=${SLURM_CLUSTER:-insar}
PARTITION=${SLURM_PARTITION:-main}
ACCOUNT=${SLURM_ACCOUNT:-insar}
DB_NAME=slurm_acct_db
DB_USER=slurm
DB_PASS=${SLURM_DB_PASS:-slurmdbd-local}
CONF_DIR=/etc/slurm
LOG_DIR=/var/log/slurm
RUN_DIR=/run/slurm
PKGS=(slurm-wlm slurmdbd munge mariadb-server)

log() { echo "[slurm-setup $(date +%T)] $*" >&2; }
die() { log "error: $*"; for f in "$LOG_DIR"/*.log; do [ -f "$f" ] && { echo "--- $f" >&2; tail -n 20 "$f" >&2; }; done; exit 1; }
[ "$(id -u)" = 0 ] || die "run as root (apt-get, daemons)"

# wait_for SECONDS DESCRIPTION COMMAND...: retry COMMAND every 0.5 s until it succeeds.
wait_for() {
  local secs=$1 what=$2; shift 2
  local end=$((SECONDS + secs))
  until "$@" >/dev/null 2>&1; do
    [ $SECONDS -lt $end ] || die "timed out after ${secs}s waiting for $what"
    sleep 0.5
  done
}
# running PIDFILE: the process named in PIDFILE is alive.
running() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }
# stop PIDFILE: end that one process (by its id) and wait until it is gone.
stop() {
  running "$1" || return 0
  local pid; pid=$(cat "$1"); kill "$pid"
  for _ in $(seq 60); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.5; done
  die "process $pid ($1) did not stop"
}
# install_file PATH MODE OWNER < content: replace PATH only when the content differs;
# returns 0 if it changed (so the daemon that reads it must be restarted).
install_file() {
  local path=$1 mode=$2 owner=$3 tmp; tmp=$(mktemp)
  cat >"$tmp"
  if [ -f "$path" ] && cmp -s "$tmp" "$path"; then
    rm -f "$tmp"; chmod "$mode" "$path"; chown "$owner" "$path"; return 1
  fi
  install -m "$mode" -o "${owner%%:*}" -g "${owner##*:}" "$tmp" "$path"; rm -f "$tmp"
  log "wrote $path"; return 0
}

# --- 1. packages -------------------------------------------------------------------------------
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  log "installing ${missing[*]} (apt-get; about 2 minutes)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${PKGS[@]}" >/dev/null
fi
for c in munged mysqld_safe slurmdbd slurmctld slurmd sacctmgr sbatch sacct sinfo; do
  command -v "$c" >/dev/null || die "$c not found after installing ${PKGS[*]}"
done
id slurm >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin slurm

# --- 2. configuration --------------------------------------------------------------------------
HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(awk '/^MemTotal:/ {print int($2 / 1024)}' /proc/meminfo)
REAL_MB=$((MEM_MB * 9 / 10))      # below the machine's, or slurmd drains the node
mkdir -p "$CONF_DIR" "$LOG_DIR" "$RUN_DIR" /var/spool/slurmctld /var/spool/slurmd
chown slurm:slurm "$LOG_DIR" "$RUN_DIR" /var/spool/slurmctld /var/spool/slurmd

restart_ctld=false restart_dbd=false
# No cgroups (containers, no systemd): linuxproc process tracking, no task plugin, no gathering.
if install_file "$CONF_DIR/slurm.conf" 644 root:root <<CONF
# Written by scripts/slurm/setup-single-node.sh: single-node test cluster, no cgroups.
ClusterName=$CLUSTER
SlurmctldHost=$HOST
SlurmUser=slurm
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=$RUN_DIR/slurmctld.pid
SlurmdPidFile=$RUN_DIR/slurmd.pid
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
AccountingStoreFlags=job_comment
JobCompType=jobcomp/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
SlurmctldTimeout=30
SlurmdTimeout=60
InactiveLimit=0
KillWait=5
MinJobAge=300
NodeName=$HOST CPUs=$CPUS RealMemory=$REAL_MB State=UNKNOWN
PartitionName=$PARTITION Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
CONF
then restart_ctld=true; fi

if install_file "$CONF_DIR/slurmdbd.conf" 600 slurm:slurm <<CONF
# Written by scripts/slurm/setup-single-node.sh.
AuthType=auth/munge
DbdHost=localhost
SlurmUser=slurm
PidFile=$RUN_DIR/slurmdbd.pid
LogFile=$LOG_DIR/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageUser=$DB_USER
StoragePass=$DB_PASS
StorageLoc=$DB_NAME
CONF
then restart_dbd=true; fi

# --- 3. munge ----------------------------------------------------------------------------------
mkdir -p /run/munge && chown munge:munge /run/munge && chmod 755 /run/munge
[ -s /etc/munge/munge.key ] || { mungekey --create 2>/dev/null || /usr/sbin/create-munge-key -f; chown munge:munge /etc/munge/munge.key; chmod 400 /etc/munge/munge.key; }
if ! running /run/munge/munged.pid; then
  log "starting munged"
  runuser -u munge -- munged
fi
wait_for 20 "munge" bash -c 'munge -n | unmunge'

# --- 4. MariaDB and the accounting database ----------------------------------------------------
mkdir -p /run/mysqld && chown mysql:mysql /run/mysqld
if ! mysqladmin ping >/dev/null 2>&1; then
  log "starting mariadb"
  setsid nohup mysqld_safe --user=mysql >/var/log/mysqld_safe.out 2>&1 </dev/null &
  wait_for 60 "mariadb" mysqladmin ping
fi
mysql -u root <<SQL
CREATE DATABASE IF NOT EXISTS $DB_NAME;
CREATE USER IF NOT EXISTS '$DB_USER'@'localhost' IDENTIFIED BY '$DB_PASS';
ALTER USER '$DB_USER'@'localhost' IDENTIFIED BY '$DB_PASS';
GRANT ALL ON $DB_NAME.* TO '$DB_USER'@'localhost';
FLUSH PRIVILEGES;
SQL

# --- 5. slurmdbd, then the cluster and account --------------------------------------------------
if $restart_dbd; then stop $RUN_DIR/slurmdbd.pid; fi
if ! running $RUN_DIR/slurmdbd.pid; then
  log "starting slurmdbd"
  slurmdbd
fi
wait_for 60 "slurmdbd (sacctmgr list cluster)" sacctmgr -n list cluster
if ! sacctmgr -n -P list cluster format=cluster | grep -qx "$CLUSTER"; then
  sacctmgr -i add cluster "$CLUSTER" >/dev/null
fi
if ! sacctmgr -n -P list account format=account | grep -qx "$ACCOUNT"; then
  sacctmgr -i add account "$ACCOUNT" Cluster="$CLUSTER" Description="insar-baseline test" >/dev/null
fi
ME=$(id -un)
if ! sacctmgr -n -P list association cluster="$CLUSTER" user="$ME" format=account | grep -qx "$ACCOUNT"; then
  sacctmgr -i add user "$ME" Account="$ACCOUNT" Cluster="$CLUSTER" >/dev/null
fi

# --- 6. slurmctld, slurmd ----------------------------------------------------------------------
if $restart_ctld; then stop $RUN_DIR/slurmd.pid; stop $RUN_DIR/slurmctld.pid; fi
if ! running $RUN_DIR/slurmctld.pid; then
  log "starting slurmctld"
  slurmctld
fi
wait_for 60 "slurmctld (scontrol ping)" bash -c 'scontrol ping | grep -q UP'
if ! running $RUN_DIR/slurmd.pid; then
  log "starting slurmd"
  slurmd
fi
# A node left down/drained by an earlier run (e.g. a stopped slurmd) is put back into service.
state() { sinfo -h -n "$HOST" -o %T 2>/dev/null | head -n1; }
for _ in $(seq 120); do
  case "$(state)" in
    idle|mixed|allocated) break ;;
    down*|drain*|fail*) scontrol update nodename="$HOST" state=resume >/dev/null 2>&1 || true ;;
  esac
  sleep 0.5
done
case "$(state)" in idle|mixed|allocated) ;; *) die "node $HOST is '$(state)', not idle" ;; esac
log "node $HOST is $(state) (partition $PARTITION, $CPUS CPUs, ${REAL_MB} MB)"

# --- 7. smoke test -----------------------------------------------------------------------------
out=$(mktemp)
timeout 120 sbatch --wait --quiet -A "$ACCOUNT" -p "$PARTITION" -o "$out" --wrap hostname \
  || die "sbatch --wrap hostname did not complete"
grep -qx "$HOST" "$out" || die "sbatch job printed '$(cat "$out")', expected $HOST"
rm -f "$out"
log "ready: cluster $CLUSTER, partition $PARTITION, account $ACCOUNT (sbatch --wrap hostname ran)"
