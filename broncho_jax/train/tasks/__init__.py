"""Task registry: `config.task` names the model family that `broncho train` trains through the shared core."""
from __future__ import annotations

import importlib

_TASKS = {
    "reactive": "broncho_jax.train.tasks.reactive:ReactiveTask",
    "gnm": "broncho_jax.train.tasks.reactive:GNMTask",
    "cyclegan": "broncho_jax.train.tasks.cyclegan:CycleGANTask",
    "vae": "broncho_jax.train.tasks.world_model:VAETask",
    "dit": "broncho_jax.train.tasks.world_model:DiTTask",
}


def get_task(name: str):
  if name not in _TASKS:
    raise ValueError(f"unknown task {name!r}; known: {sorted(_TASKS)}")
  module, _, cls = _TASKS[name].partition(":")
  return getattr(importlib.import_module(module), cls)()


def known_tasks() -> list[str]:
  return sorted(_TASKS)
