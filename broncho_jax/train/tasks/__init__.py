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
  """The task `name` of the registry, or `package.module:Class` for one outside it (a test's toy task, which a
  real `broncho train` process, killed and resumed, must be able to load as it loads the registered ones)."""
  if name not in _TASKS and ":" not in name:
    raise ValueError(f"unknown task {name!r}; known: {sorted(_TASKS)} (or package.module:Class)")
  module, _, cls = _TASKS.get(name, name).partition(":")
  return getattr(importlib.import_module(module), cls)()


def known_tasks() -> list[str]:
  return sorted(_TASKS)
