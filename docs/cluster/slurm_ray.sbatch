#!/bin/bash
# The paper's experiment grid on a SLURM allocation through Ray: one Ray head and one worker per node, then
# `aonet experiment --executor ray` on the head, one training cell per GPU. Preemption-safe and requeued.
#
#   sbatch docs/cluster/slurm_ray.sbatch           # DATA, OUT below, or from the environment (--export=ALL)
#
# Needs `pip install 'aonet[cluster]'` (Ray) on every node, and DATA and OUT on a file system all nodes share.
# How a stop is survived:
# - A worker node lost while the job runs (node failure, OOM kill): Ray retries its cells elsewhere; a retried
#   training resumes from the latest checkpoint in OUT/runs/<category>/<variant>/ (aonet.variant.run_variant
#   always trains with resume).
# - The time limit: `--signal=B:USR1@300` warns the batch shell (only it: a SIGUSR1 would end `ray start`'s
#   processes), whose trap runs `scontrol requeue`. SLURM then ends the job with SIGTERM, on which every training
#   in progress finishes its step and saves its latest checkpoint (at worst, if its Ray worker is killed first,
#   the steps since its last periodic checkpoint, train.checkpoint_every = 1000 steps, are redone), and puts the
#   job back in the queue. Preemption with PreemptMode=REQUEUE does the same without the warning.
# - The requeued job reruns this script: a fresh Ray cluster, the same `aonet experiment` command, which skips
#   every finished cell (OUT/cells/<cell>.json) and resumes every interrupted training.
#
#SBATCH --job-name=aonet-grid
#SBATCH --nodes=4
#SBATCH --exclusive
#SBATCH --ntasks-per-node=1
#SBATCH --gres=gpu:4
#SBATCH --cpus-per-task=32
#SBATCH --mem=0
#SBATCH --time=48:00:00
#SBATCH --signal=B:USR1@300
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=aonet-grid-%j.out
set -uo pipefail

DATA=${DATA:-/shared/data/ShapeNet}
OUT=${OUT:-/shared/experiments/salvi2020}
PRESET=${PRESET:-paper}
GPUS_PER_NODE=${GPUS_PER_NODE:-4}
PORT=${PORT:-6379}

requeue() {
    echo "$(date -u '+%F %T') time limit in 300 s: requeueing job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0})"
    scontrol requeue "$SLURM_JOB_ID"
}
trap requeue USR1

mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head=${nodes[0]}   # the batch shell runs on the first node of the allocation
head_ip=$(srun --nodes=1 --ntasks=1 -w "$head" hostname --ip-address | awk '{print $1}')
echo "$(date -u '+%F %T') job $SLURM_JOB_ID: Ray head $head ($head_ip:$PORT), ${#nodes[@]} node(s)"

srun --nodes=1 --ntasks=1 -w "$head" \
    ray start --head --node-ip-address="$head_ip" --port="$PORT" \
    --num-cpus="$SLURM_CPUS_PER_TASK" --num-gpus="$GPUS_PER_NODE" --block &
sleep 15
for node in "${nodes[@]:1}"; do
    srun --nodes=1 --ntasks=1 -w "$node" \
        ray start --address="$head_ip:$PORT" \
        --num-cpus="$SLURM_CPUS_PER_TASK" --num-gpus="$GPUS_PER_NODE" --block &
done
sleep 15
ray status --address="$head_ip:$PORT" || true

# --address auto finds the cluster started on this (the head) node; "$head_ip:$PORT" works from anywhere
aonet experiment --executor ray --address auto \
    --data "$DATA" --out "$OUT" --preset "$PRESET" --all-class --extra-variants attn1234,adain --no-progress &
pid=$!
wait "$pid"
rc=$?
while kill -0 "$pid" 2> /dev/null; do # the trap interrupted `wait`: keep waiting until SLURM ends the job
    wait "$pid"
    rc=$?
done
echo "$(date -u '+%F %T') aonet experiment exited $rc"
ray stop --force > /dev/null 2>&1 || true
exit $rc

# One box with several GPUs needs no Ray: `aonet experiment --gpus 0,1,2,3 ...` runs one cell per GPU (a process
# pool); in an sbatch script use `--nodes=1 --gres=gpu:4` and the same trap (docs/cluster/slurm_train.sbatch
# shows the exit-code variant for a single `aonet train`).
# Dataset builds, generation and evaluation scale out the same way on the running cluster:
#   aonet build-data --synthetic --out "$DATA" --executor ray --address auto
#   aonet generate ... --executor ray --address auto;   aonet eval ... --executor ray --address auto
