#!/usr/bin/env bash
# What one GPU gets: runs `broncho bench accelerator --json` (about 5-10 minutes on one GPU) and prints its JSON.
#
#   launch/gpu_check.sh              # uses the python on PATH (or $PYTHON): jax installed for your GPU
#   launch/gpu_check.sh --quick      # extra arguments go to the benchmark (--quick: the CPU smoke-test sizes)
#
# What it installs: nothing, when the python it finds already imports broncho_jax and its jax has a GPU backend
# (install jax for your CUDA/ROCm yourself first: https://docs.jax.dev/en/latest/installation.html). Otherwise it
# creates .venv-gpu/ in the project, then `pip install -e .` and, only if that jax still has no GPU backend,
# `pip install "jax[cuda12]"` (NVIDIA, CUDA 12 wheels). Nothing beyond the project and jax; set NO_INSTALL=1 to
# forbid even that and fail instead.
#
# The JSON: backend, device_kind, device_count, depthwise (what depthwise="auto" builds: "grouped" on a GPU),
# paper-size reactive training samples/s in float32 and bfloat16 (batch 256 or the largest that fits), the
# batch-1 control step latency (p50/p99 ms), the paper-size critic decision (s) and DiT training samples/s
# (broncho_jax/bench/accelerator.py says how each is measured). The paper's reference: 6.5 ms reactive
# inference on an RTX 4090. Stderr carries progress and XLA's logs; stdout is the JSON alone.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
python=${PYTHON:-python3}

has_gpu() {   # the python imports broncho_jax and its jax sees a GPU
  "$1" - <<'EOF' 2>/dev/null
import sys
import broncho_jax, jax
sys.exit(0 if any(d.platform == "gpu" for d in jax.devices()) else 1)
EOF
}

if ! has_gpu "$python"; then
  if [[ "${NO_INSTALL:-0}" == 1 ]]; then
    echo "$0: $python has no broncho_jax with a GPU-enabled jax, and NO_INSTALL=1" >&2
    exit 1
  fi
  venv="$root/.venv-gpu"
  echo "$0: $python cannot run on a GPU here; setting up $venv (the project, and jax[cuda12] if needed)" >&2
  [[ -x "$venv/bin/python" ]] || "$python" -m venv "$venv"
  "$venv/bin/pip" install -q -e . >&2
  if ! has_gpu "$venv/bin/python"; then
    "$venv/bin/pip" install -q "jax[cuda12]" >&2
  fi
  python="$venv/bin/python"
  if ! has_gpu "$python"; then
    echo "$0: jax still sees no GPU (jax.devices(): $("$python" -c 'import jax; print(jax.devices())' 2>&1))" >&2
    exit 1
  fi
fi

"$python" -c 'import jax; print("devices:", jax.devices(), file=__import__("sys").stderr)' >&2
# 10 minutes at most; the benchmark halves a batch that does not fit rather than failing.
exec timeout 600 "$python" -m broncho_jax.cli bench accelerator --json "$@"
