"""Experiment configs: Python files under `experiments/` with `get_config(arg)` returning a ConfigDict.

`load_config("experiments/reactive.py:small")` imports the file and calls `get_config("small")`;
`apply_overrides(config, ["opt.lr=3e-4", "input.mixture=[...]"])` sets dotted keys. Values are parsed as
JSON when they parse (numbers, booleans, null, lists and dicts: lists go in as JSON, not comma strings),
otherwise taken as strings; an unknown key is an error, never a silent new field.

A config path is read relative to the working directory when it exists there, else relative to the project
root (the checkout this package lives in), so `broncho train --config experiments/reactive.py:small` and the
package's own references to its experiments and launch templates work from any directory.

This package is a rank-0 leaf (docs/architecture.md): it and its modules (`model_configs`, `inputs`,
`datasets`, `closed_loop`) import only ml_collections, the standard library and other rank-0 leaves.
"""
from __future__ import annotations

import importlib.util
import json
import os
from typing import Any, Sequence

import ml_collections


PROJECT_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def project_path(*parts: str) -> str:
  """A file of the project checkout (experiments/, launch/, docs/), whatever the working directory is."""
  return os.path.join(PROJECT_ROOT, *parts)


def experiment_spec(name: str, arg: str | None = None) -> str:
  """The `path[:arg]` of the project's own experiment config `name` (e.g. "reactive.py")."""
  path = project_path("experiments", name)
  return f"{path}:{arg}" if arg is not None else path


def resolve_path(path: str) -> str:
  """`path` as given when it exists (or is absolute), else the same relative path under the project root."""
  if os.path.isabs(path) or os.path.exists(path):
    return path
  candidate = project_path(path)
  return candidate if os.path.exists(candidate) else path


def split_spec(spec: str) -> tuple[str, str | None]:
  path, _, arg = spec.partition(":")
  return path, (arg or None)


def parse_config_arg(arg: str | None, defaults: dict[str, str], variant: str = "small") -> dict[str, str]:
  """The argument of `get_config(arg)`: `variant[,key=value...]` with keys limited to `defaults`' (strings)."""
  parts = (arg or variant).split(",")
  out = {"variant": parts[0], **defaults}
  for p in parts[1:]:
    k, _, v = p.partition("=")
    if k not in out or k == "variant":
      raise ValueError(f"unknown config argument {k!r}; known: {sorted(set(out) - {'variant'})}")
    out[k] = v
  return out


def load_module(path: str):
  path = resolve_path(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"config file {path!r} does not exist")
  name = "broncho_config_" + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  if not hasattr(module, "get_config"):
    raise ValueError(f"{path} has no get_config(arg) function")
  return module


def load_config(spec: str) -> ml_collections.ConfigDict:
  path, arg = split_spec(spec)
  module = load_module(path)
  config = module.get_config(arg) if arg is not None else module.get_config()
  if not isinstance(config, ml_collections.ConfigDict):
    raise TypeError(f"{path}: get_config must return an ml_collections.ConfigDict, got {type(config).__name__}")
  return config


def parse_value(text: str) -> Any:
  try:
    return json.loads(text)
  except json.JSONDecodeError:
    return text


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> ml_collections.ConfigDict:
  for item in overrides:
    key, sep, raw = item.partition("=")
    if not sep:
      raise ValueError(f"override {item!r} must look like key.path=value")
    key = key.strip().removeprefix("--config.").removeprefix("config.")
    set_path(config, key, parse_value(raw))
  return config


def set_path(config: ml_collections.ConfigDict, dotted: str, value: Any) -> None:
  parts = dotted.split(".")
  node = config
  for p in parts[:-1]:
    if p not in node:
      raise KeyError(f"unknown config key {dotted!r} (no {p!r})")
    node = node[p]
  leaf = parts[-1]
  if leaf not in node:
    raise KeyError(f"unknown config key {dotted!r}; known here: {sorted(node.keys())}")
  current = node[leaf]
  # ConfigDict keeps a field's type; allow int -> float, and anything into a None placeholder or a list.
  if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
    value = float(value)
  try:
    node[leaf] = value
  except TypeError as e:
    if current is not None and not isinstance(current, (list, tuple)):
      raise TypeError(f"config key {dotted!r} is {type(current).__name__}, got {value!r}") from e
    with node.ignore_type():
      node[leaf] = value


def dataclass_kwargs(cls, d, tuple_fields: Sequence[str] = ()) -> dict[str, Any]:
  """The fields of dataclass `cls` found in `d` (a dict or ConfigDict; other keys ignored), JSON lists turned back
  into tuples for `tuple_fields` -- how a model config is rebuilt from a run's config.json."""
  import dataclasses
  d = dict(d.to_dict() if isinstance(d, ml_collections.ConfigDict) else d)
  names = {f.name for f in dataclasses.fields(cls)}
  kw = {k: v for k, v in d.items() if k in names}
  for name in tuple_fields:
    if name in kw:
      kw[name] = tuple(int(v) for v in kw[name])
  return kw
