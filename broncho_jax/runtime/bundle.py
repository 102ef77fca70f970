"""Loading a runtime bundle: verify everything, then deserialize the jax.export functions.

A bundle is trusted only after every check passed, in this order (docs/bundle_format.md):
  1. manifest.json parses, has the expected schema, and its own content digest (`manifest_sha256`) matches;
  2. the format version is one this runtime reads;
  3. every listed file exists and its SHA-256 matches (a tampered or truncated file is named in the error);
  4. jax compatibility (below), and the exported functions were lowered for this machine's platform;
  5. weights (.npz, read with allow_pickle=False: never unpickled) match the function's expected names,
     shapes and dtypes exactly.
Any failure is a `BundleError` saying which file and what is wrong.

jax compatibility policy: jax.export guarantees that an artifact serialized by jax X deserializes and runs on
any newer jax for at least 6 months (backward compatibility), but not on an older one. So a runtime jax
older than the exporting jax is refused (unless `allow_jax_mismatch=True`, at your own risk); a newer one is
accepted with a warning in `Bundle.warnings`; and each function's calling-convention version must be in the
range this jax supports, whatever the version numbers say.

Only numpy, jax, the standard library and broncho_jax.actions (numpy only) are imported here.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.export
import numpy as np

# The format's contract (constants, manifest checks, hashes, weights) is shared with the writer: formats/bundle.py.
from broncho_jax.formats.bundle import (BUNDLE_FORMAT, BUNDLE_FORMAT_VERSION, CRITIC_ARGS, CRITIC_OUTPUTS,  # noqa: F401
                                        INITIAL_STATE_FILE, MANIFEST_FILE, POLICY_ARGS, POLICY_FUNCTION,
                                        POLICY_OUTPUTS, BundleError, check_manifest_fields, load_npz,
                                        named_specs, read_manifest, spec, verify_files, version_tuple)

def declared_io(exported, arg_names, out_names) -> tuple[dict, dict]:
  """The (inputs, outputs) specs of an exported function, named as the manifest names them."""
  args = jax.tree_util.tree_unflatten(exported.in_tree, exported.in_avals)[0][1:]
  outs = jax.tree_util.tree_unflatten(exported.out_tree, exported.out_avals)
  flat = lambda tree: jax.tree_util.tree_flatten_with_path(tree)[0]   # noqa: E731
  return named_specs(flat(dict(zip(arg_names, args)))), named_specs(flat(dict(zip(out_names, outs))))


def _runtime_platform() -> str:
  return jax.devices()[0].platform   # 'cpu', 'gpu', 'tpu'


def check_compatibility(manifest: dict, allow_jax_mismatch: bool = False) -> list[str]:
  """Raises BundleError where the bundle cannot run here; returns warnings where it can but differs."""
  warnings = []
  where = f"{MANIFEST_FILE}"
  made, here = version_tuple(manifest["jax_version"]), version_tuple(jax.__version__)
  if here < made:
    msg = (f"{where}: exported with jax {manifest['jax_version']}, this runtime has jax {jax.__version__}: "
           f"jax.export artifacts are not forward compatible; upgrade jax or re-export with this version")
    if not allow_jax_mismatch:
      raise BundleError(msg)
    warnings.append(msg + " (allowed by allow_jax_mismatch)")
  elif here > made:
    warnings.append(f"exported with jax {manifest['jax_version']}, running on jax {jax.__version__} "
                    f"(supported: jax.export is backward compatible for at least 6 months)")
  lo, hi = (jax.export.minimum_supported_calling_convention_version,
            jax.export.maximum_supported_calling_convention_version)
  platform = _runtime_platform()
  accepted = {"cpu": ("cpu",), "gpu": ("cuda", "rocm"), "tpu": ("tpu",)}.get(platform, (platform,))
  for name, entry in manifest["functions"].items():
    ccv = entry["calling_convention_version"]
    if not lo <= ccv <= hi:
      raise BundleError(f"{where}: function {name!r} uses calling convention {ccv}; jax {jax.__version__} "
                        f"supports {lo}..{hi}")
    if not set(accepted) & set(entry["platforms"]):
      raise BundleError(f"{where}: function {name!r} was exported for {entry['platforms']}, this machine runs "
                        f"{platform}; re-export with platforms including {accepted[0]!r}")
  return warnings


def _check_arrays(arrays: dict[str, np.ndarray], avals: dict, path: str) -> None:
  missing, extra = sorted(set(avals) - set(arrays)), sorted(set(arrays) - set(avals))
  if missing or extra:
    raise BundleError(f"{path}: arrays do not match the exported function (missing {missing[:5]}, "
                      f"unexpected {extra[:5]})")
  for k, aval in avals.items():
    a = arrays[k]
    shape_ok = len(a.shape) == len(aval.shape) and all(
        not isinstance(d, int) or d == s for d, s in zip(aval.shape, a.shape))
    if not shape_ok or a.dtype != aval.dtype:
      raise BundleError(f"{path}: {k!r} is {a.dtype}{list(a.shape)}, the function expects "
                        f"{aval.dtype}{list(aval.shape)}")


# ------------------------------------------------------------------------------------------ loaded
class ExportedFunction:
  """A deserialized function with its weights on the device: `fn(*args)` calls `exported(weights, *args)`."""

  def __init__(self, name: str, exported: jax.export.Exported, weights: dict[str, Any]):
    self.name, self.exported = name, exported
    # Once, committed to the device: no host->device copy of the weights per call, and every call sees the
    # same argument placement as the state the function returns (a mismatch recompiles on the 2nd call).
    self.device = jax.devices()[0]
    self.weights = jax.device_put(weights, self.device)
    self._call = jax.jit(exported.call)

  @property
  def arg_avals(self) -> tuple:
    return jax.tree_util.tree_unflatten(self.exported.in_tree, self.exported.in_avals)[0]

  def __call__(self, *args):
    return self._call(self.weights, *args)


class Policy:
  """The streaming policy step with its state held between calls (one episode at a time, batch 1)."""

  def __init__(self, fn: ExportedFunction, initial_state: dict[str, np.ndarray], image_shape: tuple[int, ...],
               actions: list[str]):
    self.fn, self.image_shape, self.actions = fn, tuple(image_shape), list(actions)
    self._initial = jax.device_put(initial_state, fn.device)
    self.reset()

  def reset(self) -> None:
    """Forget history and the cached goal embedding (a new episode)."""
    self.state = self._initial

  def _check_image(self, x, what: str) -> np.ndarray:
    x = np.asarray(x)
    if x.shape != self.image_shape or x.dtype != np.uint8:
      raise ValueError(f"{what} must be uint8 {self.image_shape}, got {x.dtype}{x.shape}")
    return x[None]

  def step(self, frame, goal, goal_changed: bool) -> tuple[np.ndarray, np.ndarray]:
    """One control cycle: (logits (A,) float32, top-k action indices (k,) best first)."""
    f = self._check_image(frame, "frame")
    g = self._check_image(goal, "goal")
    logits, topk, self.state = self.fn(self.state, f, g, np.asarray([bool(goal_changed)]))
    return np.asarray(logits[0]), np.asarray(topk[0])

  def warmup(self) -> None:
    """Compile the step now (the first call traces and compiles), then start a fresh episode."""
    z = np.zeros(self.image_shape, np.uint8)
    self.step(z, z, True)
    self.step(z, z, False)
    self.reset()


@dataclasses.dataclass
class Bundle:
  path: str
  manifest: dict
  functions: dict[str, ExportedFunction]
  policy: Policy
  warnings: list[str]

  @property
  def actions(self) -> list[str]:
    return list(self.manifest["actions"])

  @property
  def image_shape(self) -> tuple[int, int, int]:
    return tuple(self.manifest["image_shape"])

  @property
  def critic(self) -> ExportedFunction | None:
    entry = self.manifest.get("critic")
    return self.functions.get(entry["function"]) if isinstance(entry, dict) and "function" in entry else None


def load_function(bundle_dir: str, name: str, entry: dict) -> ExportedFunction:
  path = os.path.join(bundle_dir, entry["file"])
  with open(path, "rb") as f:
    blob = f.read()
  try:
    exported = jax.export.deserialize(bytearray(blob))
  except Exception as e:  # noqa: BLE001 -- any failure here means the artifact cannot be run
    raise BundleError(f"{path}: cannot deserialize ({type(e).__name__}: {e})") from None
  weights_path = os.path.join(bundle_dir, entry["weights"])
  weights = load_npz(weights_path)
  args = jax.tree_util.tree_unflatten(exported.in_tree, exported.in_avals)[0]
  if not args or not isinstance(args[0], dict):
    raise BundleError(f"{path}: the function's first argument must be the weights dict")
  _check_arrays(weights, args[0], weights_path)
  return ExportedFunction(name, exported, weights)


def _check_critic(bundle_dir: str, manifest: dict, functions: dict[str, ExportedFunction]) -> None:
  """The critic entry must name a loaded function with the critic's calling convention: a wrong one would
  otherwise load and fail only at the first consensus, with a pytree error, mid-flight."""
  entry = manifest.get("critic")
  if entry is None:
    return
  path = os.path.join(bundle_dir, MANIFEST_FILE)
  if not isinstance(entry, dict) or not isinstance(entry.get("function"), str):
    raise BundleError(f"{path}: 'critic' must be null or an object with a 'function' name, got {entry!r}")
  name = entry["function"]
  if name not in functions:
    raise BundleError(f"{path}: critic.function {name!r} is not in 'functions' ({sorted(functions)})")
  fn = functions[name]
  args = fn.arg_avals[1:]
  outs = jax.tree_util.tree_unflatten(fn.exported.out_tree, fn.exported.out_avals)
  expected = f"({', '.join(CRITIC_ARGS)}) -> ({', '.join(CRITIC_OUTPUTS)})"
  if len(args) != len(CRITIC_ARGS) or not isinstance(outs, (tuple, list)) or len(outs) != len(CRITIC_OUTPUTS):
    raise BundleError(f"{path}: critic.function {name!r} takes {len(args)} arguments after the weights and "
                      f"returns {len(outs) if isinstance(outs, (tuple, list)) else 1} outputs, a critic is "
                      f"{expected}")
  inputs, outputs = declared_io(fn.exported, CRITIC_ARGS, CRITIC_OUTPUTS)
  declared = manifest["functions"][name]
  if inputs != declared["inputs"] or outputs != declared["outputs"]:
    raise BundleError(f"{path}: critic.function {name!r} declares inputs {sorted(declared['inputs'])} and outputs "
                      f"{sorted(declared['outputs'])}, a critic is {expected}")


def load_bundle(bundle_dir: str, allow_jax_mismatch: bool = False) -> Bundle:
  """Verifies a bundle directory (see the module docstring) and loads its functions."""
  manifest = read_manifest(bundle_dir)
  check_manifest_fields(bundle_dir, manifest)
  verify_files(bundle_dir, manifest)
  warnings = check_compatibility(manifest, allow_jax_mismatch)
  functions = {name: load_function(bundle_dir, name, entry) for name, entry in manifest["functions"].items()}
  policy_fn = functions[manifest["policy"]]
  inputs, outputs = declared_io(policy_fn.exported, POLICY_ARGS, POLICY_OUTPUTS)
  entry = manifest["functions"][manifest["policy"]]
  if inputs != entry["inputs"] or outputs != entry["outputs"]:
    raise BundleError(f"{bundle_dir}/{entry['file']}: the function's inputs/outputs differ from what the "
                      f"manifest declares (a policy file from another export?)")
  if inputs["frame"]["shape"][1:] != list(manifest["image_shape"]) or inputs["frame"]["dtype"] != "uint8":
    raise BundleError(f"{bundle_dir}/{MANIFEST_FILE}: image_shape {manifest['image_shape']} but the policy takes "
                      f"{inputs['frame']['dtype']}{inputs['frame']['shape']} frames")
  if len(manifest["actions"]) == 0 or policy_fn.exported.out_avals[0].shape[-1] != len(manifest["actions"]):
    raise BundleError(f"{bundle_dir}/{MANIFEST_FILE}: {len(manifest['actions'])} action names, the policy "
                      f"emits {policy_fn.exported.out_avals[0].shape[-1]} logits")
  state_path = os.path.join(bundle_dir, INITIAL_STATE_FILE)
  if INITIAL_STATE_FILE not in manifest["files"]:
    raise BundleError(f"{bundle_dir}/{MANIFEST_FILE}: {INITIAL_STATE_FILE} is not among the hashed files")
  state = load_npz(state_path)
  _check_arrays(state, policy_fn.arg_avals[1], state_path)
  _check_critic(bundle_dir, manifest, functions)
  policy = Policy(policy_fn, state, tuple(manifest["image_shape"]), manifest["actions"])
  return Bundle(os.path.abspath(bundle_dir), manifest, functions, policy, warnings)
