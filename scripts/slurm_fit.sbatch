#!/bin/bash
# A multi-node `motvla fit` on SLURM: one task per GPU, Lightning reads the SLURM environment (ranks, nodes,
# master address) itself. Submit from the repository root on a shared filesystem:
#
#   MOTVLA_BAGEL_DIR=/models/BAGEL-7B-MoT sbatch --nodes 4 scripts/slurm_fit.sbatch stages/de_sft_14b.yaml
#   sbatch --nodes 2 scripts/slurm_fit.sbatch stages/ae_dp_14b.yaml
#   sbatch --nodes 2 scripts/slurm_fit.sbatch stages/de_sft.yaml --config configs/strategy/fsdp2.yaml
#
# Everything after the stage file is passed to `motvla fit` (more --config fragments, --trainer.* overrides).
# A job that SLURM stops (time limit, preemption) gets SIGTERM 120 s early (--signal below): the
# CheckpointOnSigterm callback saves last.ckpt and the run exits 143; `--requeue` then restarts the job, which
# resumes from that checkpoint (MOTVLA_RESUME=1, the default here, adds --ckpt_path last once one exists).
#SBATCH --job-name=motvla
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --mem=0
#SBATCH --time=24:00:00
#SBATCH --signal=TERM@120
#SBATCH --requeue
#SBATCH --output=runs/slurm/%x-%j.out
set -euo pipefail

STAGE=${1:?usage: sbatch [--nodes N] scripts/slurm_fit.sbatch stages/<stage>.yaml [motvla fit arguments]}
shift
GPUS_PER_NODE=${SLURM_GPUS_ON_NODE:-${SLURM_NTASKS_PER_NODE:-8}}
NODES=${SLURM_JOB_NUM_NODES:-1}

# NCCL: the fabric between nodes. Set NCCL_SOCKET_IFNAME / NCCL_IB_HCA to your cluster's interfaces when NCCL
# picks the wrong one (NCCL_DEBUG=INFO shows its choice); NCCL_ASYNC_ERROR_HANDLING ends a rank whose peer died
# instead of leaving it waiting.
export NCCL_ASYNC_ERROR_HANDLING=${NCCL_ASYNC_ERROR_HANDLING:-1}
export TORCH_NCCL_ASYNC_ERROR_HANDLING=${TORCH_NCCL_ASYNC_ERROR_HANDLING:-1}
# motvla's own deadline on its collectives (metrics gather, the save after SIGTERM): a wedged rank ends the job
export MOTVLA_COLLECTIVE_TIMEOUT=${MOTVLA_COLLECTIVE_TIMEOUT:-1800}
# DeepSpeed compiles its ops once per machine; keep them on the shared filesystem for every node
export TORCH_EXTENSIONS_DIR=${TORCH_EXTENSIONS_DIR:-$PWD/runs/torch_extensions}
# W&B: rank 0 logs (Lightning's WandbLogger), one group per job so that requeued parts land together
export WANDB_RUN_GROUP=${WANDB_RUN_GROUP:-slurm-${SLURM_JOB_ID:-local}}

ARGS=(fit --config "$STAGE" "$@" --trainer.num_nodes "$NODES" --trainer.devices "$GPUS_PER_NODE"
      --trainer.logger.init_args.group "$WANDB_RUN_GROUP")
if [[ "${MOTVLA_RESUME:-1}" == 1 && ( "${SLURM_RESTART_COUNT:-0}" -gt 0 ) ]]; then
  ARGS+=(--ckpt_path last)  # a requeued job continues from its last checkpoint
fi
mkdir -p runs/slurm
echo "[slurm_fit] $NODES node(s) x $GPUS_PER_NODE GPU(s): motvla ${ARGS[*]}"
srun --kill-on-bad-exit=1 python -m motvla.cli "${ARGS[@]}"
