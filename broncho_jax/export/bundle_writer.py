"""`broncho export`: a trained run -> a runtime bundle (jax.export functions + .npz weights + manifest).

The bundle is what leaves the training environment: the thin runtime (broncho_jax/runtime/) loads it with
numpy and jax alone, so nothing here may end up *inside* the bundle that needs flax to read. Hence:
- each function is exported with `jax.export` as a pure function whose weights are ARGUMENTS (a dict of
  named arrays), not constants baked into the StableHLO: the weights live in a plain `.npz`, can be
  inspected, diffed and hashed on their own, and one exported step serves every checkpoint of a shape;
- the NNX graph is flattened to stable names ("obs_encoder/blocks/0/dw/kernel") and rebuilt from them
  inside the traced function; the RNG streams of dropout (unused in eval mode) stay behind as constants;
- the stream state (history embeddings, cached goal embedding) is a dict of named arrays in and out, so
  the runtime keeps it between cycles without knowing the model.
The manifest (docs/bundle_format.md) records versions, every input/output shape and dtype, the action
enum, the run config and the SHA-256 of every file; `runtime/bundle.py` refuses anything that disagrees.

`export_function(name, fn, example_args, weights)` on a `BundleWriter` is the hook every exported function
goes through; the world-model critic's export (export/critic.py) reuses it and fills the manifest's `critic`
slot.
"""
from __future__ import annotations

import datetime
import json
import os
from typing import Any, Callable

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
from flax import nnx

from broncho_jax import actions as A
from broncho_jax.models import policy_step as PS
from broncho_jax.train import restore
# The format's constants and hashing are shared with the loader (formats/bundle.py): they cannot drift apart.
from broncho_jax.formats.bundle import (BUNDLE_FORMAT, BUNDLE_FORMAT_VERSION, INITIAL_STATE_FILE, MANIFEST_FILE,
                                        POLICY_ARGS, POLICY_FUNCTION, POLICY_OUTPUTS, canonical_manifest_digest,
                                        named_specs, path_name, sha256_file)
from broncho_jax.constants import FRAME_HEIGHT, FRAME_WIDTH

IMAGE_SHAPE = (FRAME_HEIGHT, FRAME_WIDTH, 3)

class BundleWriter:
  """Collects exported functions into `out_dir`; `finish()` writes the manifest with every file's hash."""

  def __init__(self, out_dir: str, platforms: tuple[str, ...] = ("cpu",), overwrite: bool = False):
    manifest = os.path.join(out_dir, MANIFEST_FILE)
    if os.path.exists(manifest):
      if not overwrite:
        raise FileExistsError(f"{out_dir}: a bundle is already there (pass overwrite=True to replace it)")
      os.remove(manifest)   # first: a half-rewritten directory must not look like a finished bundle
    os.makedirs(out_dir, exist_ok=True)
    self.out_dir, self.platforms = out_dir, tuple(platforms)
    self.functions: dict[str, dict] = {}
    self.files: list[str] = []

  def export_function(self, name: str, fn: Callable, example_args: tuple, weights: dict[str, Any], *,
                      arg_names: tuple[str, ...] | None = None, out_names: tuple[str, ...] | None = None) -> dict:
    """Exports `fn(weights, *example_args)` as `<name>.jaxexport` with its weights in `<name>.weights.npz`.

    `weights` is a flat {name: array} dict (the names become the .npz keys); `example_args` fixes the shapes
    and dtypes of the other arguments (arrays or jax.ShapeDtypeStruct, any pytree of dicts/tuples; symbolic
    dimensions allowed); `arg_names`/`out_names` name the top-level arguments/outputs in the manifest.
    Returns the manifest entry (also kept for `finish`).
    """
    if not name.isidentifier():
      raise ValueError(f"function name must be an identifier, got {name!r}")
    if name in self.functions:
      raise ValueError(f"function {name!r} is already in this bundle")
    weights_np = {k: np.asarray(v) for k, v in weights.items()}
    for k, v in weights_np.items():
      if v.dtype == object or not (np.issubdtype(v.dtype, np.number) or v.dtype == np.bool_):
        raise ValueError(f"weight {k!r} has dtype {v.dtype}: only numeric arrays go into a bundle")
    weight_specs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in weights_np.items()}
    exported = jax.export.export(jax.jit(fn), platforms=self.platforms)(weight_specs, *example_args)
    fn_file, w_file = f"{name}.jaxexport", f"{name}.weights.npz"
    with open(os.path.join(self.out_dir, fn_file), "wb") as f:
      f.write(exported.serialize())
    np.savez(os.path.join(self.out_dir, w_file), **weights_np)
    out_tree = jax.tree_util.tree_unflatten(exported.out_tree, exported.out_avals)
    in_args = jax.tree_util.tree_unflatten(exported.in_tree, exported.in_avals)[0][1:]
    if arg_names is not None:
      in_args = dict(zip(arg_names, in_args, strict=True))
    if out_names is not None:
      out_tree = dict(zip(out_names, out_tree, strict=True))
    entry = {"file": fn_file, "weights": w_file, "num_weights": len(weights_np),
             "num_parameters": int(sum(v.size for v in weights_np.values())),
             "inputs": named_specs(jax.tree_util.tree_flatten_with_path(in_args)[0]),
             "outputs": named_specs(jax.tree_util.tree_flatten_with_path(out_tree)[0]),
             "platforms": list(exported.platforms),
             "calling_convention_version": int(exported.calling_convention_version)}
    self.functions[name] = entry
    self.files += [fn_file, w_file]
    return entry

  def finish(self, fields: dict) -> dict:
    manifest = {"format": BUNDLE_FORMAT, "format_version": BUNDLE_FORMAT_VERSION,
                "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "jax_version": jax.__version__, "jaxlib_version": jaxlib.__version__,
                **fields, "functions": self.functions,
                "files": {f: sha256_file(os.path.join(self.out_dir, f)) for f in sorted(self.files)}}
    manifest["manifest_sha256"] = canonical_manifest_digest(manifest)
    tmp = os.path.join(self.out_dir, MANIFEST_FILE + ".tmp")
    with open(tmp, "w") as f:
      json.dump(manifest, f, indent=1, sort_keys=True)
    os.replace(tmp, os.path.join(self.out_dir, MANIFEST_FILE))  # the manifest last: it marks the bundle done
    return manifest


# ------------------------------------------------------------------------------------- policy step
def split_weights(params: PS.StreamParams):
  """(graphdef, flat weights {name: array}, treedef, rng state) of a prepared policy."""
  graphdef, rng_state, rest = nnx.split(params.model, nnx.RngState, ...)
  leaves, treedef = jax.tree_util.tree_flatten_with_path(rest)
  names = [path_name(p) for p, _ in leaves]
  if len(set(names)) != len(names):
    raise ValueError("weight names collide after flattening; the model's state has ambiguous paths")
  return graphdef, dict(zip(names, (v for _, v in leaves))), treedef, rng_state


def policy_function(params: PS.StreamParams, kind: str, k: int = PS.MAX_TOP_K):
  """The pure step `f(weights, state, frame, goal, goal_changed) -> (logits, topk, new_state)`.

  `kind` "stream" (reactive agent: cached embeddings) or "history" (GNM: the last P frames).
  """
  graphdef, weights, treedef, rng_state = split_weights(params)
  names = list(weights)

  def rebuild(w):
    rest = jax.tree_util.tree_unflatten(treedef, [w[n] for n in names])
    return PS.StreamParams.from_state(*nnx.split(nnx.merge(graphdef, rng_state, rest)))

  def step(w, state, frame, goal, goal_changed):
    p = rebuild(w)
    if kind == "stream":
      logits, topk, new = PS.stream_step(p, PS.StreamState(**state), frame, goal, goal_changed, k=k)
      return logits, topk.astype(jnp.int32), new._asdict()
    logits, topk, new = PS.history_step(p, PS.HistoryState(**state), frame, goal, k=k)
    return logits, topk.astype(jnp.int32), new._asdict()

  return step, weights


def initial_state(params: PS.StreamParams, kind: str, batch_size: int = 1) -> dict:
  if kind == "stream":
    return PS.init_stream_state(params, batch_size)._asdict()
  return PS.init_history_state(params, batch_size, IMAGE_SHAPE[:2])._asdict()


def export_bundle(workdir: str, out_dir: str, *, critic=None, batch_size: int | str = 1,
                  platforms: tuple[str, ...] = ("cpu",), overwrite: bool = False, model=None,
                  config=None, quantize: str = "float32") -> dict:
  """Exports the latest checkpoint of a reactive/GNM run to a bundle directory; returns the manifest.

  `batch_size` 1 (the robot) or "b" for a symbolic batch (batched simulation). `platforms` are the
  backends the StableHLO is lowered for (e.g. ("cpu", "cuda")). `model`/`config` skip restoring the
  checkpoint (tests and in-memory models); otherwise `train.restore.load_run(workdir)` restores it.
  `critic`: an `agents.critic.Critic` (export.critic.load_critic / random_critic) exported beside the policy.
  `quantize` is the weight format of the step (`policy_step.QUANTIZATIONS`): "float32" as trained,
  "bf16" dot kernels, or "int8" (`policy_step.INT8_STEP`: the head's Dense layers and the wide pointwise
  convs, ~0.6-0.7x the float32 step's latency on a CPU). The runtime runs every format alike: the
  dequantisation is inside the exported function. Check a quantized run closed-loop before flying it
  (`broncho flight-report --run R --quantize int8` flies the same weights).
  """
  PS.check_quantization(quantize)   # before restoring anything
  if model is None:
    config, _, model = restore.load_run(workdir)
  task = str(config.task)
  kind = {"reactive": "stream", "gnm": "history"}.get(task)
  if kind is None:
    raise ValueError(f"{workdir}: task {task!r} has no policy export (known: reactive, gnm)")
  params = PS.quantized_params(model, quantize)
  fn, weights = policy_function(params, kind)
  state = initial_state(params, kind)
  if isinstance(batch_size, str):
    (b,) = jax.export.symbolic_shape(batch_size)
  elif batch_size == 1:
    b = 1
  else:
    raise ValueError(f"batch_size must be 1 or a symbolic name like 'b', got {batch_size!r}")
  state_spec = {k: jax.ShapeDtypeStruct((b,) + tuple(v.shape[1:]), v.dtype) for k, v in state.items()}
  image = jax.ShapeDtypeStruct((b,) + IMAGE_SHAPE, jnp.uint8)
  changed = jax.ShapeDtypeStruct((b,), jnp.bool_)
  writer = BundleWriter(out_dir, platforms, overwrite)
  writer.export_function(POLICY_FUNCTION, fn, (state_spec, image, image, changed), weights,
                         arg_names=POLICY_ARGS, out_names=POLICY_OUTPUTS)
  np.savez(os.path.join(out_dir, INITIAL_STATE_FILE), **{k: np.asarray(v) for k, v in state.items()})
  writer.files.append(INITIAL_STATE_FILE)
  critic_entry = None
  if critic is not None:
    from broncho_jax.export import critic as critic_export   # local: critic.py builds on this module's writer
    critic_entry = critic_export.export_to_writer(writer, critic)
  cfg = config.to_dict() if hasattr(config, "to_dict") else dict(config)
  mcfg = cfg.get("model", {})
  return writer.finish({
      "task": task, "kind": kind, "actions": A.action_names(), "image_shape": list(IMAGE_SHAPE),
      "image_dtype": "uint8", "context_size": int(mcfg.get("context_size", 1)),
      "fusion": mcfg.get("fusion") if kind == "stream" else None, "top_k": PS.MAX_TOP_K,
      "quantize": quantize,
      "batch_size": batch_size if isinstance(batch_size, str) else int(batch_size),
      "policy": POLICY_FUNCTION, "critic": critic_entry, "config": json.loads(json.dumps(cfg, default=str)),
      "source": {"workdir": os.path.abspath(workdir) if workdir else None, "checkpoint_step":
                 restore.latest_step(workdir) if workdir else None}})
