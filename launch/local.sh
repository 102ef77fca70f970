#!/usr/bin/env bash
# Runs N copies of a command on this machine as one jax.distributed job over 127.0.0.1.
#
#   launch/local.sh 2 broncho train --config experiments/reactive.py:tiny --workdir runs/two_process
#   launch/local.sh 1 broncho train ...      # one process: the command alone, no distributed set-up
#
# Process i gets JAX_COORDINATOR_ADDRESS=127.0.0.1:PORT, JAX_NUM_PROCESSES=N, JAX_PROCESS_ID=i, which
# broncho_jax.train.distributed.maybe_initialize turns into jax.distributed.initialize (with gloo collectives
# on CPU). This is how a multi-host job is rehearsed on one machine before it goes to SLURM or Kubernetes.
#
# Environment:
#   PORT       coordinator port (default: a free one)
#   LOG_DIR    write process i's output to LOG_DIR/process_i.log (default: all to this terminal)
#   BIND_GPUS  1: process i sees only GPU i (CUDA_VISIBLE_DEVICES=i); default: every process sees every device
set -euo pipefail

usage() { echo "usage: $0 NUM_PROCESSES COMMAND [ARGS...]" >&2; exit 2; }
(( $# >= 2 )) || usage
n=$1; shift
[[ "$n" =~ ^[1-9][0-9]*$ ]] || { echo "$0: NUM_PROCESSES must be a positive integer, got '$n'" >&2; usage; }

if (( n == 1 )); then
  exec "$@"
fi

free_port='import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
port=${PORT:-$("${PYTHON:-python3}" -c "$free_port")}
[[ -n "${LOG_DIR:-}" ]] && mkdir -p "$LOG_DIR"

pids=()
stop_all() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap 'stop_all; exit 130' INT TERM

for (( i = 0; i < n; i++ )); do
  vars=(JAX_COORDINATOR_ADDRESS="127.0.0.1:$port" JAX_NUM_PROCESSES="$n" JAX_PROCESS_ID="$i")
  [[ "${BIND_GPUS:-0}" == 1 ]] && vars+=(CUDA_VISIBLE_DEVICES="$i")
  if [[ -n "${LOG_DIR:-}" ]]; then
    env "${vars[@]}" "$@" > "$LOG_DIR/process_$i.log" 2>&1 &
  else
    env "${vars[@]}" "$@" &
  fi
  pids+=($!)
done

# The first process to fail stops the others: a peer left waiting in a collective would hang forever.
status=0
for (( k = 0; k < n; k++ )); do
  if ! wait -n; then
    status=1
    stop_all
  fi
done
exit $status
