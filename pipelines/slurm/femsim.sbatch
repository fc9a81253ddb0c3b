#!/usr/bin/env bash
# One femsim shard of a Slurm job array, submitted by submit.sh as
#   femsim.sbatch BIN OBJECTS GRASPS OUT SHARDS YOUNGS
#SBATCH --job-name=defgrasp-femsim
set -euo pipefail
BIN=$1 OBJECTS=$2 GRASPS=$3 OUT=$4 SHARDS=$5 YOUNGS=$6
k=${SLURM_ARRAY_TASK_ID:?run as a job array}
threads=${SLURM_CPUS_PER_TASK:-1}
out=$(printf '%s/sims/part-%04d.parquet' "$OUT" "$k")
# --resume: a requeued task skips the grasps its earlier attempt finished.
exec "$BIN/femsim" --objects "$OBJECTS" --grasps "$GRASPS" --youngs "$YOUNGS" \
  --shard "$k/$SHARDS" -j "$threads" --resume -o "$out"
