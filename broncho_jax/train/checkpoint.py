"""Orbax checkpoints holding train state and the data iterator's state together.

Async saves (the train loop goes on while the host writes), keep the newest N, resume from the latest
step in the work directory, restore onto another device count (the abstract target carries the new
shardings), and a params-only export for the runtime's bundles.
"""
from __future__ import annotations

import os
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp


class Checkpointer:
  def __init__(self, directory: str, keep: int = 3, save_every: int = 1000, async_save: bool = True):
    self.directory = os.path.abspath(directory)
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, save_interval_steps=max(int(save_every), 1),
                                           enable_async_checkpointing=async_save, create=True)
    self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "data"))

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def should_save(self, step: int, force: bool = False) -> bool:
    """Whether `save(step, ..., force)` would write a checkpoint (the save interval, or forced)."""
    return bool(force) or self.manager.should_save(int(step))

  def save(self, step: int, state: Any, data_iterator=None, force: bool = False) -> bool:
    """Saves (async unless configured otherwise): `state`'s buffers must stay untouched until the write
    finishes, so a caller that donates them to its next step passes a copy (see `train.loop`)."""
    items = {"state": ocp.args.StandardSave(state)}
    if data_iterator is not None:
      items["data"] = _iterator_save(data_iterator)
    return self.manager.save(int(step), args=ocp.args.Composite(**items), force=force)

  def restore(self, abstract_state: Any, data_iterator=None, step: int | None = None):
    """State restored into the structure/shardings of `abstract_state`; the iterator is restored in place."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    items = {"state": ocp.args.StandardRestore(abstract_state)}
    if data_iterator is not None:
      items["data"] = (grain.checkpoint.CheckpointRestore(data_iterator) if _is_grain(data_iterator)
                       else ocp.args.JsonRestore())
    restored = self.manager.restore(step, args=ocp.args.Composite(**items))
    if data_iterator is not None and not _is_grain(data_iterator):
      data_iterator.set_state(restored["data"])
    return restored["state"]

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def _is_grain(it) -> bool:
  return isinstance(it, grain.DatasetIterator)


def _iterator_save(it):
  # grain iterators use grain's own handler (one file per process); any other iterator with
  # get_state/set_state (a wrapper, a custom source) is saved as JSON.
  return grain.checkpoint.CheckpointSave(it) if _is_grain(it) else ocp.args.JsonSave(it.get_state())


def abstract_like(state: Any, sharding=None) -> Any:
  """ShapeDtypeStructs of a state, optionally re-targeted to `sharding` (restore onto other devices)."""
  def leaf(x):
    s = sharding if sharding is not None else getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)
  return jax.tree.map(leaf, state)


def export_params(path: str, params: Any) -> None:
  """Params only (no optimizer, no iterator): the input of `broncho export`."""
  ckptr = ocp.StandardCheckpointer()
  ckptr.save(os.path.abspath(path), params, force=True)
  ckptr.wait_until_finished()


def load_params(path: str, abstract_params: Any | None = None) -> Any:
  ckptr = ocp.StandardCheckpointer()
  if abstract_params is None:
    return ckptr.restore(os.path.abspath(path))
  return ckptr.restore(os.path.abspath(path), abstract_params)
