#!/usr/bin/env bash
# Spread femsim over a Slurm job array, then build the graphs from the shard directory (no merge
# step: every defgrasp reader takes a directory of Parquet shards as one table).
#
#   pipelines/slurm/submit.sh [--dry-run] [--shards N] [--youngs LIST] [--partition P] \
#       [--cpus-per-task C] [--mem M] [--time-femsim T] [--time-graphify T] \
#       OBJECTS.parquet GRASPS.parquet OUTDIR
#
# --cpus-per-task (default: the CPUs of this machine, at most 4) must fit the nodes, or the
# array pends forever; --mem (e.g. 4G; default: the partition's) and the time limits
# (default 04:00:00 per femsim shard, 01:00:00 for graphify) are passed to sbatch.
#
# Writes OUTDIR/sims/part-KKKK.parquet (one per array task, each `femsim --shard K/N`) and then
# OUTDIR/graphs.parquet. With --dry-run it prints the sbatch commands instead of submitting them.
# BIN (default: target/release of this checkout) must be visible on the compute nodes.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
dry=0 shards=32 youngs=5e5 partition="" time_femsim=04:00:00 time_graphify=01:00:00 mem=""
cpus=$(nproc 2>/dev/null || echo 1)
[ "$cpus" -gt 4 ] && cpus=4
BIN=${BIN:-$root/target/release}
while [ $# -gt 0 ]; do
  case $1 in
    --dry-run) dry=1; shift ;;
    --shards) shards=$2; shift 2 ;;
    --youngs) youngs=$2; shift 2 ;;
    --partition) partition=$2; shift 2 ;;
    --cpus-per-task) cpus=$2; shift 2 ;;
    --mem) mem=$2; shift 2 ;;
    --time-femsim) time_femsim=$2; shift 2 ;;
    --time-graphify) time_graphify=$2; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    -*) echo "submit.sh: error: unknown option $1" >&2; exit 2 ;;
    *) break ;;
  esac
done
if [ $# -ne 3 ]; then
  echo "submit.sh: error: need OBJECTS GRASPS OUTDIR (see --help)" >&2
  exit 2
fi
objects=$1 grasps=$2 out=$3
case $shards in ''|*[!0-9]*|0) echo "submit.sh: error: --shards must be a positive integer" >&2; exit 2 ;; esac
case $cpus in ''|*[!0-9]*|0) echo "submit.sh: error: --cpus-per-task must be a positive integer" >&2; exit 2 ;; esac
for f in "$objects" "$grasps"; do
  [ -e "$f" ] || [ $dry -eq 1 ] || { echo "submit.sh: error: '$f' does not exist" >&2; exit 2; }
done

part=(--cpus-per-task "$cpus")
[ -n "$partition" ] && part+=(--partition "$partition")
[ -n "$mem" ] && part+=(--mem "$mem")
femsim_cmd=(sbatch --parsable "${part[@]}" --job-name defgrasp-femsim --array "0-$((shards - 1))"
  --time "$time_femsim" --output "$out/logs/femsim-%a.log"
  "$here/femsim.sbatch" "$BIN" "$objects" "$grasps" "$out" "$shards" "$youngs")
run() {
  if [ $dry -eq 1 ]; then printf '%q ' "$@"; echo; else "$@"; fi
}
if [ $dry -eq 1 ]; then
  echo "mkdir -p $out/sims $out/logs"
  run "${femsim_cmd[@]}"
  jid='$FEMSIM_JOB'
else
  mkdir -p "$out/sims" "$out/logs"
  jid=$("${femsim_cmd[@]}")
  echo "submitted femsim array job $jid ($shards shards)" >&2
fi
graphify_cmd=(sbatch --parsable "${part[@]}" --job-name defgrasp-graphify --dependency "afterok:$jid"
  --time "$time_graphify" --output "$out/logs/graphify.log"
  --wrap "$BIN/graphify --objects $objects --grasps $grasps --sims $out/sims -o $out/graphs.parquet")
run "${graphify_cmd[@]}"
