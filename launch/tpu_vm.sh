#!/usr/bin/env bash
# One `broncho train` on every worker of a Cloud TPU VM slice (v4-16, v5e-32, ...): one JAX process per worker.
#
#   TPU_NAME=my-slice ZONE=us-central2-b launch/tpu_vm.sh --config experiments/reactive.py:paper \
#       --workdir /mnt/shared/runs/reactive_paper
#   TPU_NAME=my-slice ZONE=us-central2-b launch/tpu_vm.sh --setup     # clone/update the repo and install it
#
# Every worker runs the same command (the multi-controller model). The coordinator is worker 0's internal IP,
# and each worker is told its index, so broncho_jax.train.distributed initialises jax.distributed from
# JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID exactly as on SLURM or Kubernetes, without
# relying on TPU metadata detection. The work directory must be a filesystem every worker mounts (NFS/Filestore,
# or a bucket through gcsfuse): the trainer writes it with os/orbax paths, and all processes take part in a save.
#
# Environment: TPU_NAME, ZONE (required); PROJECT (gcloud project, optional); REPO_DIR (checkout on the workers,
# default broncho-jax under the workers' home); REPO_URL (for --setup); PORT (coordinator port, default 8476);
# GCLOUD (default gcloud; `echo` prints the commands instead of running them).
set -euo pipefail

: "${TPU_NAME:?set TPU_NAME to the TPU VM slice name}"
: "${ZONE:?set ZONE to the slice zone}"
GCLOUD=${GCLOUD:-gcloud}
REPO_DIR=${REPO_DIR:-broncho-jax}   # relative to the home directory on the workers
PORT=${PORT:-8476}
project=()
[[ -n "${PROJECT:-}" ]] && project=(--project "$PROJECT")

usage="usage: $0 --setup | --config experiments/FILE.py[:arg] --workdir DIR [--config.k=v ...]"
(( $# )) || { echo "$usage" >&2; exit 2; }

tpu_ssh() {  # tpu_ssh WORKER COMMAND
  "$GCLOUD" compute tpus tpu-vm ssh "$TPU_NAME" --zone "$ZONE" "${project[@]}" --worker="$1" --command "$2"
}

if [[ "$1" == "--setup" ]]; then
  : "${REPO_URL:?set REPO_URL to clone from}"
  tpu_ssh all "set -e; [ -d $REPO_DIR ] || git clone $REPO_URL $REPO_DIR; cd $REPO_DIR && git pull --ff-only && \
    python3 -m pip install -q -e . 'jax[tpu]'"
  exit 0
fi

# Internal IPs of the workers, in worker order.
read -r -a ips <<< "$("$GCLOUD" compute tpus tpu-vm describe "$TPU_NAME" --zone "$ZONE" "${project[@]}" \
  --format='value(networkEndpoints[].ipAddress)' | tr ';,' '  ')"
n=${#ips[@]}
(( n >= 1 )) || { echo "found no workers for $TPU_NAME" >&2; exit 1; }
if [[ "$GCLOUD" == echo ]]; then n=${NUM_WORKERS:-2}; ips=(10.0.0.2); fi   # dry run: no slice to ask

train_args=$(printf '%q ' "$@")
pids=()
for (( i = 0; i < n; i++ )); do
  tpu_ssh "$i" "cd $REPO_DIR && JAX_COORDINATOR_ADDRESS=${ips[0]}:$PORT JAX_NUM_PROCESSES=$n JAX_PROCESS_ID=$i \
    python3 -m broncho_jax.cli train --no-progress $train_args" &
  pids+=($!)
done
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
exit $status
