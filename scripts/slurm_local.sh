#!/usr/bin/env bash
# A real one-node SLURM on localhost, for CI and for trying the cluster profile on one machine.
#   bash scripts/slurm_local.sh start    install Debian's slurm-wlm + munge if missing, start munged
#                                        (as user munge), slurmctld and slurmd (node `localhost`,
#                                        $(nproc) CPUs, the machine's real memory), wait until
#                                        `sinfo` shows the node idle
#   bash scripts/slurm_local.sh stop     stop every daemon it started, by its pid file
#   bash scripts/slurm_local.sh status   the daemons' pids and `sinfo`
# Idempotent: start with the daemons up only checks the node; stop with nothing running is a no-op.
# Everything (slurm.conf, state, spool, pid files, logs) lives under $SLURM_LOCAL_DIR (default
# ${TMPDIR:-/tmp}/scan3dmm-slurm); /etc/slurm/slurm.conf is a symlink to that slurm.conf so that
# sinfo/sbatch/squeue find it without SLURM_CONF (a slurm.conf there that this script did not
# write is left alone, and SLURM_CONF must then be exported: the script says so). No slurmdbd:
# status queries go through squeue (profiles/slurm-local: slurm-status-command squeue), and
# MinJobAge=300 keeps finished jobs visible to squeue for 5 minutes. Runs as root (as CI does);
# no systemd needed (daemons started directly).
set -euo pipefail
DIR="${SLURM_LOCAL_DIR:-${TMPDIR:-/tmp}/scan3dmm-slurm}"
CONF="$DIR/slurm.conf"
SYS_CONF=/etc/slurm/slurm.conf
MUNGE_RUN=/run/munge
MUNGE_PID="$MUNGE_RUN/scan3dmm-munged.pid"
NODE=localhost
WAIT_S="${SLURM_LOCAL_WAIT_S:-60}"
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"

say() { echo "[slurm_local] $*" >&2; }
alive() { [ -s "$1" ] && $SUDO kill -0 "$(cat "$1")" 2>/dev/null; }

install_missing() {
  local missing=""
  command -v slurmctld >/dev/null 2>&1 && command -v slurmd >/dev/null 2>&1 && command -v sinfo >/dev/null 2>&1 \
    || missing="slurm-wlm"
  command -v munged >/dev/null 2>&1 || missing="$missing munge"
  if [ -n "$missing" ]; then
    say "apt-get install $missing"
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq --no-install-recommends $missing >/dev/null
  fi
}

write_conf() {
  local cpus mem
  cpus=$(nproc)
  # The memory slurmd itself detects (a larger RealMemory would drain the node).
  mem=$(slurmd -C 2>/dev/null | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p')
  [ -n "$mem" ] || mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 ))
  $SUDO mkdir -p "$DIR/state" "$DIR/spool"
  cat > "$CONF.tmp" <<EOF
# written by scan3dmm scripts/slurm_local.sh: one node on localhost, no accounting database
ClusterName=scan3dmm
SlurmctldHost=localhost
SlurmUser=root
SlurmdUser=root
SlurmctldPort=6817
SlurmdPort=6818
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MinJobAge=300
KillWait=10
NodeName=$NODE NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
EOF
  mv "$CONF.tmp" "$CONF"
  if [ -L "$SYS_CONF" ] || [ ! -e "$SYS_CONF" ]; then
    $SUDO mkdir -p /etc/slurm
    $SUDO ln -sfn "$CONF" "$SYS_CONF"
  elif [ "$(readlink -f "$SYS_CONF")" != "$CONF" ]; then
    say "warning: $SYS_CONF exists and is not ours: export SLURM_CONF=$CONF for sinfo/sbatch/snakemake"
  fi
  export SLURM_CONF="$CONF"
}

start_munge() {
  if alive "$MUNGE_PID"; then return; fi
  $SUDO install -d -o munge -g munge -m 0755 "$MUNGE_RUN"
  $SUDO install -d -o munge -g munge -m 0700 "$DIR/munge"
  if [ ! -s /etc/munge/munge.key ]; then
    say "creating /etc/munge/munge.key"
    $SUDO mungekey --create --keyfile=/etc/munge/munge.key
  fi
  $SUDO chown munge:munge /etc/munge/munge.key
  $SUDO chmod 0400 /etc/munge/munge.key
  $SUDO runuser -u munge -- munged --pid-file="$MUNGE_PID" --log-file="$DIR/munge/munged.log" \
    --socket="$MUNGE_RUN/munge.socket.2" --force
  for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && return; sleep 0.2; done
  say "error: munged did not answer (log: $DIR/munge/munged.log)"; exit 1
}

node_state() { sinfo -h -N -n "$NODE" -o %t 2>/dev/null | head -1 | tr -d ' *~#'; }

start() {
  install_missing
  $SUDO mkdir -p "$DIR"
  if alive "$DIR/slurmctld.pid" && alive "$DIR/slurmd.pid" && [ "$(node_state)" = idle -o "$(node_state)" = mix -o "$(node_state)" = alloc ]; then
    say "already up ($DIR): $(sinfo -h -o '%P %a %D %t %c')"
    # another run's jobs on the one node make this run's jobs wait behind them
    [ -z "$(squeue -h -o %i 2>/dev/null)" ] || say "warning: the node already runs or queues jobs: $(squeue -h -o '%i %j %T' | head -5 | tr '\n' ';')"
    return
  fi
  write_conf
  start_munge
  # -c: start from a clean state: jobs a stopped or killed earlier run left queued would come back
  # and hold the node (a CI run beside an earlier one once found the node allocated and timed out)
  alive "$DIR/slurmctld.pid" || $SUDO slurmctld -c -f "$CONF"
  alive "$DIR/slurmd.pid" || $SUDO slurmd -f "$CONF" -N "$NODE"
  local st=""
  for i in $(seq $((WAIT_S * 2))); do
    st=$(node_state)
    case "$st" in
      idle|mix|alloc) say "up: node $NODE $st, $(nproc) CPUs; conf $CONF, logs $DIR/*.log"; return ;;
      down|drain|drng|fail) scontrol update nodename="$NODE" state=resume >/dev/null 2>&1 || true ;;
    esac
    sleep 0.5
  done
  say "error: node $NODE not idle after ${WAIT_S} s (state '${st}'); logs: $DIR/slurmctld.log $DIR/slurmd.log"
  tail -5 "$DIR/slurmctld.log" "$DIR/slurmd.log" >&2 || true
  exit 1
}

stop_pid() {  # name pidfile
  local pid
  [ -s "$2" ] || return 0
  pid=$(cat "$2")
  if $SUDO kill -0 "$pid" 2>/dev/null; then
    $SUDO kill -TERM "$pid" 2>/dev/null || true
    for _ in $(seq 50); do $SUDO kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
    if $SUDO kill -0 "$pid" 2>/dev/null; then say "$1 ($pid) did not stop: SIGKILL"; $SUDO kill -KILL "$pid" || true; fi
    say "stopped $1 ($pid)"
  fi
  $SUDO rm -f "$2"
}

stop() {
  stop_pid slurmd "$DIR/slurmd.pid"
  stop_pid slurmctld "$DIR/slurmctld.pid"
  stop_pid munged "$MUNGE_PID"
}

status() {
  for f in "$DIR/slurmctld.pid" "$DIR/slurmd.pid" "$MUNGE_PID"; do
    if alive "$f"; then echo "$(basename "$f" .pid): $(cat "$f")"; else echo "$(basename "$f" .pid): not running"; fi
  done
  command -v sinfo >/dev/null 2>&1 && sinfo 2>&1 || true
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
