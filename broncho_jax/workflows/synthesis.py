"""`broncho synthesize`: synthetic phantom instances from a trained CycleGAN run (data_pipeline/synthesis.py
builds them from any translate function; this job restores the run's generator and names the dataset after it).
"""
from __future__ import annotations

import hashlib
import os
from typing import Any

from broncho_jax.train import restore
from broncho_jax.train.tasks import cyclegan as task_lib
from data_pipeline import synthesis


def synthesize_from_workdir(cyclegan_workdir: str, explore_path: str, data_dir: str, *, batch_size: int = 32,
                            progress: bool = True) -> dict[str, Any]:
  """`synthesis.synthesize` with the latest checkpoint of a CycleGAN training run (tag: run name, step, path hash)."""
  _, _, model, step = restore.load_run(cyclegan_workdir, task="cyclegan", with_step=True)
  digest = hashlib.sha1(os.path.abspath(cyclegan_workdir).encode()).hexdigest()[:6]
  name = "".join(c if c.isalnum() else "_" for c in os.path.basename(os.path.normpath(cyclegan_workdir)))
  tag = f"{name}_step{step}_{digest}"
  return synthesis.synthesize(explore_path, task_lib.make_translate_fn(model), data_dir, tag, batch_size=batch_size,
                              progress=progress, extra_metadata={"cyclegan_workdir": os.path.abspath(cyclegan_workdir),
                                                                 "cyclegan_step": step})


def run_from_args(args) -> dict[str, Any]:
  return synthesize_from_workdir(args.cyclegan, args.explore, args.data_dir, batch_size=args.batch_size,
                                 progress=not args.no_progress)
