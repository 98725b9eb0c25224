#!/bin/bash
# Render one dataset as a Slurm job array: task I renders slice I of N (whole shards, no overlap).
#   orgdata plan /data/objaverse --out /scratch/ds --spec render_specs/paper.toml --num-slices 64
#   sbatch --array=0-63 docs/recipes/slurm_array.sbatch
#   # when all tasks are done (or: sbatch --dependency=afterany:<jobid> --wrap "orgdata merge /scratch/ds")
#   orgdata merge /scratch/ds
# INPUT and OUT must be the same paths on every node (a shared filesystem with working
# fcntl locks: NFSv4, Lustre, GPFS, BeeGFS); the plan stores absolute source paths.
#SBATCH --job-name=orgdata-render
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=12:00:00
#SBATCH --output=logs/%x-%A_%a.out
## GPU nodes: add  #SBATCH --gres=gpu:1  and DEVICE=gpu below.
set -euo pipefail

INPUT=${INPUT:-/data/objaverse}
OUT=${OUT:-/scratch/ds}
SPEC=${SPEC:-render_specs/paper.toml}
NUM_SLICES=${NUM_SLICES:-${SLURM_ARRAY_TASK_COUNT}}
WORKERS=${WORKERS:-${SLURM_CPUS_PER_TASK:-1}}   # one Blender process per worker
DEVICE=${DEVICE:-cpu}

# A requeued or resubmitted task resumes: finished objects are skipped.
orgdata render "$INPUT" --out "$OUT" --spec "$SPEC" --seed 0 --quiet \
    --workers "$WORKERS" --device "$DEVICE" \
    --shard-index "$SLURM_ARRAY_TASK_ID" --num-shards "$NUM_SLICES"
