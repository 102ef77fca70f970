"""The GNM baseline (Shah et al. 2023): MobileNetV2 encoders on stacked frames, no transformer, same data and loss.

  broncho train --config experiments/gnm.py:small,data_dir=data,scale=0.5,corpus=phantoms --workdir runs/gnm_small

Everything but the model is the reactive agent's config (`experiments/reactive.py`: data mixture, optimiser,
schedule, offline benchmark, the same `key=value` arguments), so the comparison changes only the network. The
context is the reactive agent's (P=1: current and previous frame), because the datasets hold that history.
"""
from __future__ import annotations

import dataclasses
import os

import ml_collections

from broncho_jax import configs
from broncho_jax.configs import model_configs as gnm_model

_REACTIVE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "reactive.py")


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  reactive = configs.load_module(_REACTIVE)   # config files are loaded by path, not imported as a package
  c = reactive.get_config(arg)
  a = reactive.parse_arg(arg)
  c.task = "gnm"
  c.model = ml_collections.ConfigDict(dataclasses.asdict(
      gnm_model.gnm_config(a["variant"], context_size=int(c.input.history))))
  return c


def sweep() -> list[dict]:
  """Learning rates: GNM's own recipe differs from ViNT's, so the baseline gets its lr tuned."""
  return [{"opt.lr": lr} for lr in (3e-4, 1e-3)]
