#!/bin/bash
# One preemption-safe training run on SLURM: warned 120 s before the time limit, it saves its latest checkpoint,
# requeues itself and the requeued job continues from that checkpoint with the same command.
#
#   sbatch docs/cluster/slurm_train.sbatch                      # RUN, PRESET, DATA below, or from the environment:
#   RUN=runs/chair/attn12 PRESET=paper+attn12 DATA=data/ShapeNet sbatch --export=ALL docs/cluster/slurm_train.sbatch
#   sbatch docs/cluster/slurm_train.sbatch --set data.workers=8 train.amp=bf16   # arguments go to `aonet train`
#
# How it works (aonet/training/signals.py, aonet/training/resume.py):
# - `--signal=USR1@120`: SLURM sends SIGUSR1 to the job step (`srun`) 120 s before the time limit. `aonet train`
#   finishes the step in progress, writes RUN/checkpoints/latest.safetensors (atomically) and exits 75.
# - Preemption (PreemptMode=REQUEUE) or `scancel --signal=TERM`: SIGTERM, the same save, exit 143; SLURM itself
#   requeues a preempted job that was submitted with --requeue.
# - `--resume` is always passed: on a new RUN it starts the run from --preset (nothing to resume), on a requeued
#   job it continues RUN's own config from its latest checkpoint (refusing a --preset/--set that differs from it,
#   except the runtime fields such as --data, --device, data.workers, train.max_steps): the same command line
#   serves both. A run that has already finished only loads, saves and exits 0.
# - Exit 75 or 143 -> `scontrol requeue`: the same job id waits in the queue and reruns this script.
# Other exit codes (0 done, 1 partial, 2 bad input, 3 OS error) end the job: a bad command must not loop.
#
#SBATCH --job-name=aonet-train
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=8
#SBATCH --mem=48G
#SBATCH --time=12:00:00
#SBATCH --signal=USR1@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=aonet-train-%j.out
set -uo pipefail

RUN=${RUN:-runs/chair/attn12}
PRESET=${PRESET:-paper+attn12}
DATA=${DATA:-data/ShapeNet}
AONET=${AONET:-aonet}   # e.g. "python -m aonet" inside a virtual environment

echo "$(date -u '+%F %T') job ${SLURM_JOB_ID:-?} (restart ${SLURM_RESTART_COUNT:-0}) on $(hostname): $RUN"
# srun makes `aonet train` the job step that --signal reaches (the batch shell itself is not signalled)
# shellcheck disable=SC2086  # AONET may be a command with arguments
srun $AONET train --out "$RUN" --resume --preset "$PRESET" --data "$DATA" --no-progress "$@"
rc=$?
case $rc in
    75 | 143)
        echo "$(date -u '+%F %T') stopped with exit $rc after saving $RUN/checkpoints/latest.safetensors: requeueing"
        scontrol requeue "$SLURM_JOB_ID"
        ;;
    *) echo "$(date -u '+%F %T') aonet train exited $rc" ;;
esac
exit $rc

# Multi-GPU (DDP) on one node: --gres=gpu:4 and
#   export TORCHELASTIC_SIGNALS_TO_HANDLE=SIGTERM,SIGINT,SIGUSR1
#   srun torchrun --standalone --nproc_per_node 4 -m aonet train --out "$RUN" --resume ...
# torchrun passes the signal to its workers (every rank stops at the same step, rank 0 saves), but exits with its
# own code (1), not 75: requeue when RUN/summary.json is missing instead (`aonet train` writes it only when the
# run has finished):  [[ $rc -ne 0 && ! -f $RUN/summary.json ]] && scontrol requeue "$SLURM_JOB_ID"
