#!/bin/bash
# One `broncho train` (or `broncho eval`) as a multi-node SLURM job: one task per GPU, every GPU of a node
# visible to every task.
#
#   sbatch launch/slurm/train.sbatch --config experiments/reactive.py:paper --workdir runs/reactive_paper
#   sbatch launch/slurm/train.sbatch eval --config experiments/closed_loop_phantom.py --workdir runs/cl_phantom
#   sbatch --nodes=4 launch/slurm/train.sbatch --config ... --workdir ...      # 4 nodes x 8 GPUs = 32 processes
#   broncho sweep --config experiments/reactive.py:paper --backend slurm   # an array job of this script
#
# jax.distributed.initialize() auto-detects SLURM (broncho_jax.train.distributed calls it when SLURM_NTASKS > 1):
# the coordinator is the first node of the step, the process id is SLURM_PROCID, and each task takes local
# device SLURM_LOCALID. That is why GPUs are requested per node, not per task: per-task binding would hide
# the other GPUs and every task would look for its device index in a list of one.
# A pre-empted or timed-out job re-queued with the same arguments resumes from the work directory's checkpoint.
#
# The first argument names the subcommand (train or eval) unless it is an option: then it is `train`.
#
# Environment: BRONCHO (the command; default `broncho`), BRONCHO_ROOT (directory the relative paths are under;
# default the submit directory), SWEEP_ARGS_FILE (array jobs: line SLURM_ARRAY_TASK_ID+1 holds this task's
# subcommand and arguments, shell-quoted), BRONCHO_SRUN (the launcher; default `srun --kill-on-bad-exit=1`).
#SBATCH --job-name=broncho-train
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=%x-%j.out
set -euo pipefail

cd "${BRONCHO_ROOT:-${SLURM_SUBMIT_DIR:-.}}"

args=("$@")
if [[ -n "${SWEEP_ARGS_FILE:-}" ]]; then
  [[ -n "${SLURM_ARRAY_TASK_ID:-}" ]] || { echo "SWEEP_ARGS_FILE is set but this is not an array task" >&2; exit 2; }
  line=$(sed -n "$((SLURM_ARRAY_TASK_ID + 1))p" "$SWEEP_ARGS_FILE")
  [[ -n "$line" ]] || { echo "no line $((SLURM_ARRAY_TASK_ID + 1)) in $SWEEP_ARGS_FILE" >&2; exit 2; }
  # `broncho sweep` wrote the line with shlex.join: every word is quoted, nothing in it expands.
  eval "args=($line)"
fi
usage="usage: sbatch $0 [train|eval] --config experiments/FILE.py[:arg] --workdir DIR [--config.k=v ...]"
(( ${#args[@]} )) || { echo "$usage" >&2; exit 2; }
# A sweep's line names its run's subcommand (a closed-loop experiment's runs are `broncho eval`, not
# training); by hand, a bare option list trains.
subcommand=train
if [[ "${args[0]}" != -* ]]; then
  subcommand=${args[0]}
  args=("${args[@]:1}")
fi
case "$subcommand" in
  train|eval) ;;
  *) echo "unknown subcommand '$subcommand' (train or eval)" >&2; echo "$usage" >&2; exit 2 ;;
esac

echo "broncho $subcommand ${args[*]} on ${SLURM_JOB_NUM_NODES:-1} node(s), ${SLURM_NTASKS:-1} task(s)" >&2
# Word splitting of the two variables is intended (a launcher and a command with their own arguments).
# shellcheck disable=SC2086
${BRONCHO_SRUN-srun --kill-on-bad-exit=1} ${BRONCHO:-broncho} "$subcommand" "${args[@]}"
