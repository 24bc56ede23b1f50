#!/usr/bin/env bash
# One Monte-Carlo sweep as a Slurm array: task I of N computes its slice of the same sweep
# (python -m spacejax.sweep --shard I/N) in its own folder, resumable alone; a last job
# merges the shards into the outputs of one run (docs/scaling.md, "Shards or
# jax.distributed").
#
#   SHARDS=8 OUT=out/campaign sbatch --array=0-7 examples/slurm_array.sh
#   # when all tasks are done (or chain it: sbatch --dependency=afterok:<array job id> ...):
#   SHARDS=8 OUT=out/campaign MODE=merge sbatch examples/slurm_array.sh
#
# A task that is killed, preempted or runs out of time keeps its finished chunks; submit
# the same array again (or only the failed indices, --array=3,5) and each task continues
# where it stopped (--resume) or, if its shard is complete, does nothing. Slurm sends
# SIGINT two minutes before the time limit (--signal) so that the sweep stops after the
# block in flight. Without Slurm, SLURM_ARRAY_TASK_ID=0 SHARDS=2 bash examples/slurm_array.sh
# runs task 0 here.
#
#SBATCH --job-name=spacejax-sweep
#SBATCH --cpus-per-task=8
#SBATCH --mem=8G
#SBATCH --time=02:00:00
#SBATCH --signal=INT@120
#SBATCH --output=slurm-%A_%a.out
set -euo pipefail

SHARDS=${SHARDS:?set SHARDS to the array size N (sbatch --array=0-N-1)}
OUT=${OUT:-out/campaign}
PY=${PY:-python}
# the sweep: every task must get exactly these options (merge refuses foreign shards)
SWEEP=(--n "${N_SCENARIOS:-100000}" --seed "${SEED:-0}" --t-final "${T_FINAL:-30}"
       --require 'max_tau<=60' --require 'rms_post<=0.05' --worst 0 --quiet)
RUN=()
if [ -n "${SLURM_JOB_ID:-}" ] && command -v srun >/dev/null; then RUN=(srun --ntasks=1); fi

if [ "${MODE:-shard}" = merge ]; then
    shards=()
    for ((i = 0; i < SHARDS; i++)); do shards+=("$OUT/shard_$i"); done
    # --force: a merge run again replaces its own earlier outputs; the 5 worst cases are
    # re-simulated as a single run would
    exec "${RUN[@]}" "$PY" -m spacejax.sweep merge "$OUT/merged" "${shards[@]}" \
        --worst "${WORST:-5}" --force
fi

I=${SLURM_ARRAY_TASK_ID:?run as a Slurm array task (or set SLURM_ARRAY_TASK_ID)}
DIR="$OUT/shard_$I"
if [ -f "$DIR/scenarios.parquet" ]; then
    echo "shard $I/$SHARDS is complete ($DIR/scenarios.parquet)"
    exit 0
fi
mkdir -p "$OUT"
if [ -f "$DIR/chunks/manifest.json" ]; then
    set +e
    "${RUN[@]}" "$PY" -m spacejax.sweep "${SWEEP[@]}" --shard "$I/$SHARDS" --out "$DIR" --resume
else
    set +e
    "${RUN[@]}" "$PY" -m spacejax.sweep "${SWEEP[@]}" --shard "$I/$SHARDS" --out "$DIR"
fi
rc=$?
set -e
if [ "$rc" -eq 130 ] && [ -n "${SLURM_JOB_ID:-}" ]; then
    # stopped by the time-limit signal: put this task back in the queue; it resumes
    scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}" || true
fi
exit "$rc"
