#!/usr/bin/env python3
"""Expand an experiment's sweep() into runs and launch them (logic: broncho_jax/launch_sweep.py).

  python launch/sweep.py --config experiments/reactive.py:tiny --base runs/sweep --backend local --dry-run
  python launch/sweep.py --config experiments/reactive.py:small --backend local --processes 2
  python launch/sweep.py --config experiments/reactive.py:paper --backend slurm
  python launch/sweep.py --config experiments/reactive.py:paper --backend k8s --image REG/broncho-jax --num-processes 2
  python launch/sweep.py --collect --base runs/sweep
"""
import os
import sys

# Runs from a checkout without an install: the repository root goes first on the path.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from broncho_jax import launch_sweep  # noqa: E402

if __name__ == "__main__":
  sys.exit(launch_sweep.main())
