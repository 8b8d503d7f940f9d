#!/bin/bash
# The paper's run on several nodes of 4 GPUs: one task per GPU, Lightning reads the Slurm
# environment (SLURMEnvironment: SLURM_PROCID, SLURM_LOCALID, SLURM_NODEID, SLURM_NTASKS) and
# sets up DDP itself; the first node of the allocation is the rendezvous host.
#
#   sbatch --nodes=4 scripts/slurm_train.sh                   # 4 nodes x 4 GPUs = 16 ranks
#   sbatch scripts/slurm_train.sh --ckpt_path runs/paper/version_0/checkpoints/last.ckpt
#
# Extra arguments go to train.py fit. Shards may be local (a shared filesystem) or URLs:
#   export UCO3D_SHARDS=s3://bucket/uco3d             # + AWS_* credentials, AWS_ENDPOINT_URL
# (docs/scale.md, "Training at scale").
#SBATCH --job-name=canon-paper
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=10
#SBATCH --time=48:00:00
#SBATCH --output=runs/slurm-%j.out
#SBATCH --signal=SIGUSR1@90
# (SIGUSR1 90 s before the time limit: Lightning saves a checkpoint and requeues the job)

set -euo pipefail

: "${DINOV3_WEIGHTS:?set DINOV3_WEIGHTS to the DINOv3 ViT-L/16 weights}"
: "${UCO3D_SHARDS:?set UCO3D_SHARDS to the uCO3D shard folder or URL}"
: "${PASCAL3D_SHARDS:?set PASCAL3D_SHARDS to the Pascal3D+ shard folder or URL}"

# configs/trainer/multinode.yaml reads the node count from NUM_NODES; Lightning refuses a
# num_nodes other than the allocation's.
export NUM_NODES="${SLURM_JOB_NUM_NODES:-${SLURM_NNODES:?run under sbatch or salloc}}"
# each task's dataloader workers share its --cpus-per-task; no threads inside them
export OMP_NUM_THREADS=1

mkdir -p runs
srun python train.py fit --config configs/paper.yaml --config configs/trainer/multinode.yaml "$@"
