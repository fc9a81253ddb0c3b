#!/usr/bin/env bash
# A real Slurm run of submit.sh on a throwaway one-node cluster on this machine (`make test-slurm`).
#
#   BIN=target/release bash pipelines/slurm/test-slurm.sh
#
# 1. installs Debian's slurm-wlm and munge if missing (apt-get);
# 2. starts munged, slurmctld and slurmd in a temporary directory (own munge key and socket, own
#    slurm.conf, state and logs, free ports), so a system munge or Slurm is left alone;
# 3. makes a tiny input (3 objects of ~200 vertices, 4 grasps each, two moduli);
# 4. submits it with submit.sh (4 femsim shards, then graphify) and waits for both jobs;
# 5. runs femsim and graphify single-process and checks that the shards hold the same sims rows
#    and that the Slurm graphs table equals the single-process one.
# Everything it started is stopped and the directory removed on exit (KEEP_TMP=1 keeps it); on a
# failure the daemon and job logs are printed. The daemons and jobs run as root: run it as root,
# or as a user with sudo (it re-runs itself with sudo). Exits nonzero on any failure.
# Knobs: BIN, VENV (Python with polars, for the table comparison), SLURM_TEST_TIMEOUT (seconds to
# wait for the jobs, default 600).
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
BIN=${BIN:-$root/target/release}
VENV=${VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/defgrasp/venv}
timeout_jobs=${SLURM_TEST_TIMEOUT:-600}
export PATH=$PATH:/usr/local/sbin:/usr/sbin:/sbin

say() { echo "test-slurm: $*" >&2; }
die() { say "error: $*"; exit 1; }
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# slurmd must run as root to start jobs, and munged must own its key: do it all as root.
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || die "run as root, or install sudo"
  say "not root: re-running with sudo"
  exec sudo env PATH="$PATH" BIN="$(cd "$BIN" 2>/dev/null && pwd || echo "$BIN")" VENV="$VENV" \
    SLURM_TEST_TIMEOUT="$timeout_jobs" KEEP_TMP="${KEEP_TMP:-}" bash "$here/test-slurm.sh" "$@"
fi

for b in meshgen antipodal femsim graphify; do
  [ -x "$BIN/$b" ] || die "$BIN/$b is missing: run 'make build' (or set BIN)"
done
BIN=$(cd "$BIN" && pwd)

# 1. Slurm and munge from Debian.
t_install=""
cmds=(munged munge unmunge slurmctld slurmd sbatch squeue sinfo scontrol scancel)
missing=()
for c in "${cmds[@]}"; do command -v "$c" >/dev/null || missing+=("$c"); done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing slurm-wlm and munge (missing: ${missing[*]})"
  t0=$(now)
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
  t_install=$(since "$t0")
  say "installed in ${t_install} s"
  for c in "${cmds[@]}"; do command -v "$c" >/dev/null || die "$c still missing after installing"; done
fi

# 2. A one-node cluster in a temporary directory.
tmp=$(mktemp -d "${TMPDIR:-/tmp}/defgrasp-slurm.XXXXXX")
chmod 0755 "$tmp"
pids=()   # pid files of the daemons started, in start order
jobs_submitted=()
stop_pidfile() { # stop the daemon whose pid is in file $1, by its pid; wait up to 10 s
  local f=$1 pid i
  [ -s "$f" ] || return 0
  pid=$(cat "$f")
  kill -0 "$pid" 2>/dev/null || return 0
  kill "$pid" 2>/dev/null || true
  for i in $(seq 100); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.1; done
  say "pid $pid ($f) ignored TERM: killing it"
  kill -9 "$pid" 2>/dev/null || true
}
tails() {
  local f
  for f in "$tmp"/log/*.log "$tmp"/run/logs/*.log; do
    [ -f "$f" ] || continue
    echo "----- ${f#"$tmp"/} (last 30 lines) -----" >&2
    tail -n 30 "$f" >&2
  done
}
cleanup() {
  local rc=$? i
  trap - EXIT INT TERM
  if [ $rc -ne 0 ]; then
    say "FAILED (exit $rc); logs from $tmp:"
    tails
  fi
  if [ ${#jobs_submitted[@]} -gt 0 ] && [ -n "$(squeue -h -j "$(IFS=,; echo "${jobs_submitted[*]}")" 2>/dev/null)" ]; then
    say "cancelling jobs ${jobs_submitted[*]}"
    scancel "${jobs_submitted[@]}" 2>/dev/null || true
    for i in $(seq 50); do
      [ -z "$(squeue -h -j "$(IFS=,; echo "${jobs_submitted[*]}")" 2>/dev/null)" ] && break
      sleep 0.2
    done
  fi
  for ((i = ${#pids[@]} - 1; i >= 0; i--)); do stop_pidfile "${pids[i]}"; done
  if [ -n "${KEEP_TMP:-}" ]; then say "kept $tmp"; else rm -rf "$tmp"; fi
  exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

mkdir -p "$tmp"/{munge,munge-socket,state,spool,log,pid,etc}
chmod 0700 "$tmp/munge"

# munged with its own key, socket, pid, seed and log files (the socket's directory must be
# searchable by all, the key's private)
key=$tmp/munge/munge.key sock=$tmp/munge-socket/munge.socket
dd if=/dev/urandom of="$key" bs=1024 count=1 status=none
chmod 0400 "$key"
munged --socket="$sock" --key-file="$key" --pid-file="$tmp/pid/munged.pid" \
  --seed-file="$tmp/munge/munged.seed" --log-file="$tmp/log/munged.log" \
  || die "munged did not start"
pids+=("$tmp/pid/munged.pid")
for i in $(seq 50); do [ -S "$sock" ] && break; sleep 0.1; done
munge -n -S "$sock" | unmunge -S "$sock" >/dev/null || die "munge round trip on $sock failed"

# two free TCP ports for slurmctld and slurmd
port_free() { ! (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }
free_port() { # first free port at or above $1
  local p=$1
  while ! port_free "$p"; do p=$((p + 1)); done
  echo "$p"
}
ctld_port=$(free_port $((16817 + RANDOM % 1000 * 2)))
slurmd_port=$(free_port $((ctld_port + 1)))

node=$(hostname -s 2>/dev/null || uname -n | cut -d. -f1)
ncpu=$(nproc)
mem_mb=$(awk '/^MemTotal:/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)
conf=$tmp/etc/slurm.conf
cat > "$conf" <<EOF
# throwaway one-node cluster of pipelines/slurm/test-slurm.sh
ClusterName=defgrasp-test
SlurmctldHost=$node(127.0.0.1)
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$sock
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
ReturnToService=2
MinJobAge=600
DependencyParameters=kill_invalid_depend
MailProg=/bin/true
StateSaveLocation=$tmp/state
SlurmdSpoolDir=$tmp/spool
SlurmctldPidFile=$tmp/pid/slurmctld.pid
SlurmdPidFile=$tmp/pid/slurmd.pid
SlurmctldLogFile=$tmp/log/slurmctld.log
SlurmdLogFile=$tmp/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
NodeName=$node NodeAddr=127.0.0.1 CPUs=$ncpu RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF=$conf
say "cluster in $tmp: node $node, $ncpu CPUs, ${mem_mb} MB, ports $ctld_port/$slurmd_port"

wait_pidfile() { # wait up to 10 s for the daemon of pid file $1 ($2: its name) to be up
  local i
  for i in $(seq 100); do
    [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null && return 0
    sleep 0.1
  done
  die "$2 did not start (see $2.log below)"
}
slurmctld -f "$conf" || die "slurmctld did not start"
pids+=("$tmp/pid/slurmctld.pid")
wait_pidfile "$tmp/pid/slurmctld.pid" slurmctld
slurmd -f "$conf" -N "$node" || die "slurmd did not start"
pids+=("$tmp/pid/slurmd.pid")
wait_pidfile "$tmp/pid/slurmd.pid" slurmd

state=""
for i in $(seq 120); do
  state=$(sinfo -h -N -n "$node" -o %T 2>/dev/null | head -n1 || true)
  [ "$state" = idle ] && break
  sleep 0.5
done
[ "$state" = idle ] || die "node $node not idle after 60 s (state: '${state:-no answer}'); sinfo -R: $(sinfo -h -R 2>&1 | tr '\n' ' ')"
say "node $node is idle"

# 3. A tiny input.
in=$tmp/input
mkdir -p "$in"
youngs=5e4,5e5
"$BIN/meshgen" family --families cuboid,cylinder,ellipsoid --per-family 1 --seed 0 \
  --target-vertices 200 -q -o "$in/objects.parquet"
"$BIN/antipodal" -i "$in/objects.parquet" --count 4 --seed 0 -q -o "$in/grasps.parquet"

# 4. The recipe, for real.
run=$tmp/run
t_submit=$(now)
graphify_job=$(bash "$here/submit.sh" --shards 4 --cpus-per-task 1 --mem 1G --youngs "$youngs" \
  --time-femsim 00:10:00 --time-graphify 00:10:00 \
  "$in/objects.parquet" "$in/grasps.parquet" "$run" 2> "$tmp/submit.err") \
  || { cat "$tmp/submit.err" >&2; die "submit.sh failed"; }
cat "$tmp/submit.err" >&2
femsim_job=$(sed -n 's/^submitted femsim array job \([0-9][0-9]*\).*/\1/p' "$tmp/submit.err")
graphify_job=${graphify_job%%;*}
[ -n "$femsim_job" ] && [ -n "$graphify_job" ] || die "no job ids from submit.sh"
jobs_submitted=("$femsim_job" "$graphify_job")
say "femsim array job $femsim_job, graphify job $graphify_job"

# wait until every task has a final state (squeue -t all keeps finished jobs for MinJobAge)
terminal='^(COMPLETED|FAILED|CANCELLED|TIMEOUT|OUT_OF_MEMORY|NODE_FAIL|PREEMPTED|BOOT_FAIL|DEADLINE)$'
deadline=$(( $(date +%s) + timeout_jobs ))
while :; do
  states=$(squeue -h -r -t all -j "$femsim_job,$graphify_job" -o '%i %T' | sort -V) || die "squeue failed"
  n=$(echo "$states" | grep -c . || true)
  # the 4 array tasks and graphify, all in a final state
  if [ "$n" -ge 5 ] && ! echo "$states" | awk '{ print $2 }' | grep -Evq "$terminal"; then break; fi
  # a failed shard leaves graphify never runnable: stop waiting
  if echo "$states" | grep -Eq "^${femsim_job}_[0-9]+ (FAILED|CANCELLED|TIMEOUT|OUT_OF_MEMORY|NODE_FAIL)"; then
    sleep 1
    states=$(squeue -h -r -t all -j "$femsim_job,$graphify_job" -o '%i %T' | sort -V)
    break
  fi
  [ "$(date +%s)" -lt "$deadline" ] || { echo "$states" >&2; die "jobs not done after ${timeout_jobs} s"; }
  sleep 0.5
done
t_slurm=$(since "$t_submit")
echo "$states" | sed 's/^/test-slurm:   /' >&2
bad=$(echo "$states" | awk '$2 != "COMPLETED"')
[ -z "$bad" ] || die "not every job completed ($(echo "$bad" | paste -sd, -)); job logs below"
for k in 0 1 2 3; do
  [ -s "$(printf '%s/sims/part-%04d.parquet' "$run" "$k")" ] || die "shard $k wrote no sims part"
done
[ -s "$run/graphs.parquet" ] || die "graphify job wrote no $run/graphs.parquet"
say "Slurm part done in ${t_slurm} s"

# 5. The same, single-process, and the comparison.
ref=$tmp/ref
mkdir -p "$ref"
"$BIN/femsim" --objects "$in/objects.parquet" --grasps "$in/grasps.parquet" --youngs "$youngs" \
  -q -o "$ref/sims.parquet"
"$BIN/graphify" --objects "$in/objects.parquet" --grasps "$in/grasps.parquet" \
  --sims "$ref/sims.parquet" -q -o "$ref/graphs.parquet"
# same_rows WHAT A B KEYS: A (a table, or a directory of part-*.parquet shards, which must not
# share a row) holds the rows of B, compared with polars after sorting by KEYS; prints how
same_rows() {
  "$VENV/bin/python" - "$@" <<'PY'
import sys, glob, os, polars as pl
what, a_path, b_path, keys = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4].split(",")
parts = sorted(glob.glob(f"{a_path}/part-*.parquet")) if os.path.isdir(a_path) else [a_path]
a = pl.concat([pl.read_parquet(p) for p in parts])
b = pl.read_parquet(b_path)
if a.schema != b.schema:
    sys.exit(f"{what}: schemas differ:\n{a.schema}\n{b.schema}")
if a.height != b.height:
    sys.exit(f"{what}: {a.height} rows vs {b.height}")
if len(parts) > 1 and a.select(keys).is_duplicated().any():
    sys.exit(f"{what}: a row is in more than one shard")
a, b = a.sort(keys), b.sort(keys)
if not a.equals(b):
    cols = [c for c in a.columns if not a.select(c).equals(b.select(c))]
    sys.exit(f"{what}: contents differ in columns {cols}")
source = f"the {len(parts)} shards equal" if len(parts) > 1 else "equal in content to"
print(f"{source} the single-process table ({a.height} rows, {a.width} columns, sorted by {','.join(keys)})")
PY
}
[ -x "$VENV/bin/python" ] || die "$VENV/bin/python (polars) is missing: run 'make setup' or set VENV"
if cmp -s "$run/graphs.parquet" "$ref/graphs.parquet"; then
  graphs_eq="byte-identical to the single-process table"
else
  graphs_eq=$(same_rows graphs "$run/graphs.parquet" "$ref/graphs.parquet" \
    object_id,grasp_id,youngs_modulus) || die "the Slurm graphs table differs from the single-process one"
fi
say "graphs: $graphs_eq"
sims_eq=$(same_rows sims "$run/sims" "$ref/sims.parquet" object_id,grasp_id,youngs_modulus,substep) \
  || die "the femsim shards differ from the single-process sims table"
say "sims: $sims_eq"

# 6. Summary.
cat <<EOF
test-slurm: OK
  cluster:       one node $node ($ncpu CPUs), slurm $(sinfo -V | awk '{ print $2 }'), in $tmp ($([ -n "${KEEP_TMP:-}" ] && echo kept || echo removed on exit))
  jobs:          femsim array $femsim_job (4 shards, 1 CPU each), graphify $graphify_job (afterok:$femsim_job)
  slurm wall:    ${t_slurm} s from submit to both jobs done
  graphs:        $graphs_eq
  sims:          $sims_eq${t_install:+
  apt install:   ${t_install} s}
EOF
