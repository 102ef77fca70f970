"""Task registry: `config.task` names the model family that `broncho train` trains through the shared core."""
from __future__ import annotations

import importlib
import os

_TASKS = {
    "reactive": "broncho_jax.train.tasks.reactive:ReactiveTask",
    "gnm": "broncho_jax.train.tasks.reactive:GNMTask",
    "cyclegan": "broncho_jax.train.tasks.cyclegan:CycleGANTask",
    "vae": "broncho_jax.train.tasks.world_model:VAETask",
    "dit": "broncho_jax.train.tasks.world_model:DiTTask",
}


# `package.module:Class` tasks outside the registry load only from modules this variable lists (comma-separated):
# a run directory's config.json names its task, and reading a run must not import whatever module it names.
EXTRA_TASK_MODULES_ENV = "BRONCHO_TASK_MODULES"


def get_task(name: str):
  """The task `name` of the registry, or `package.module:Class` for one outside it whose module is listed in
  $BRONCHO_TASK_MODULES (a test's toy task, which a real `broncho train` process, killed and resumed, must be
  able to load as it loads the registered ones)."""
  if name not in _TASKS:
    module = name.partition(":")[0]
    allowed = {m.strip() for m in os.environ.get(EXTRA_TASK_MODULES_ENV, "").split(",") if m.strip()}
    if ":" not in name or module not in allowed:
      raise ValueError(f"unknown task {name!r}; known: {sorted(_TASKS)} (or package.module:Class with the module "
                       f"listed in ${EXTRA_TASK_MODULES_ENV})")
  module, _, cls = _TASKS.get(name, name).partition(":")
  return getattr(importlib.import_module(module), cls)()


def known_tasks() -> list[str]:
  return sorted(_TASKS)
