#!/bin/bash
# Train one system on a SLURM allocation: srun starts one torchrun per node, torchrun starts
# RANKS_PER_NODE ranks there, and the ranks of all nodes meet at the c10d rendezvous on the
# allocation's first node (docs/model.md, "Training on a cluster").
#
#   sbatch --nodes=8 --cpus-per-task=16 --export=ALL,RANKS_PER_NODE=16 --time=12:00:00 \
#       presets/slurm/train.sbatch --config presets/train/paper.toml --data /corpus --out /shared/run1
#
# Everything after the script's name goes to `python -m ddcccae_core train` on every rank.
# --out must be on a file system every node sees: rank 0 writes the checkpoint there and
# every rank reads it to resume. Submitting the same command again resumes the run from its
# last checkpoint, with the same or another number of nodes and ranks (the log says which).
# Settings (environment; sbatch --export=ALL,NAME=VALUE or exported before sbatch):
#   RANKS_PER_NODE     ranks on each node (default 1)
#   THREADS_PER_RANK   torch threads per rank (default: the task's CPUs / RANKS_PER_NODE, at least 1)
#   DDCCCAE_PYTHON     the Python with the pinned requirements (default: python3 on the PATH)
#   DDCCCAE_ROOT       this repository (default: the folder sbatch was run from)
#   RDZV_PORT          the rendezvous port on the first node (default: 20000 + job id mod 20000)
#   TRAIN_TIMEOUT_S    seconds the ranks wait for each other before the run stops (default 600)
#SBATCH --job-name=ddcccae-train
#SBATCH --ntasks-per-node=1
#SBATCH --output=ddcccae-train-%j.log
set -euo pipefail

PY="${DDCCCAE_PYTHON:-python3}"
ROOT="${DDCCCAE_ROOT:-$SLURM_SUBMIT_DIR}"
RANKS="${RANKS_PER_NODE:-1}"
CPUS="${SLURM_CPUS_PER_TASK:-$RANKS}"
THREADS="${THREADS_PER_RANK:-$(( CPUS / RANKS > 0 ? CPUS / RANKS : 1 ))}"
HEAD="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)"
PORT="${RDZV_PORT:-$(( 20000 + SLURM_JOB_ID % 20000 ))}"
TIMEOUT="${TRAIN_TIMEOUT_S:-600}"

export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export OMP_NUM_THREADS="$THREADS"
echo "ddcccae train: job $SLURM_JOB_ID, $SLURM_JOB_NUM_NODES node(s) x $RANKS rank(s), $THREADS thread(s) per rank, rendezvous $HEAD:$PORT"

# torchrun is `python -m torch.distributed.run`; --kill-on-bad-exit: a node whose torchrun
# fails ends the step on every node at once (the others would stop at the timeout anyway).
srun --kill-on-bad-exit=1 "$PY" -m torch.distributed.run \
    --nnodes="$SLURM_JOB_NUM_NODES" --nproc-per-node="$RANKS" \
    --rdzv-backend=c10d --rdzv-endpoint="$HEAD:$PORT" --rdzv-id="$SLURM_JOB_ID" \
    --rdzv-conf="join_timeout=$TIMEOUT" --max-restarts=0 \
    -m ddcccae_core train --threads "$THREADS" --timeout "$TIMEOUT" "$@"
