"""The bundle format's contract (docs/bundle_format.md): its constants, the manifest's reading and checks,
file hashes and the weights' reading, shared by the writer (broncho_jax/export) and the runtime's loader
(broncho_jax/runtime/bundle.py), so the two cannot drift apart. numpy, json and the standard library only.

Every failure is a `BundleError` naming the file and what is wrong.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import zipfile
import zlib

import numpy as np

from broncho_jax import actions as A

BUNDLE_FORMAT = "broncho-bundle"
BUNDLE_FORMAT_VERSION = 1
MANIFEST_FILE = "manifest.json"
INITIAL_STATE_FILE = "initial_state.npz"
POLICY_FUNCTION = "policy_step"
POLICY_ARGS = ("state", "frame", "goal", "goal_changed")      # after the weights dict
POLICY_OUTPUTS = ("logits", "topk", "state")
CRITIC_ARGS = ("history_frames", "candidates", "target_view")   # after the weights (agents/critic.py uses these)
CRITIC_OUTPUTS = ("scores", "best")
MAX_CONTEXT_SIZE = 32      # frames of history: the paper's models use 1..5; anything near this is a broken manifest

_REQUIRED = {"format": str, "format_version": int, "jax_version": str, "jaxlib_version": str, "task": str,
             "kind": str, "actions": list, "image_shape": list, "context_size": int, "top_k": int,
             "policy": str, "config": dict, "functions": dict, "files": dict, "manifest_sha256": str}
_FUNCTION_REQUIRED = {"file": str, "weights": str, "inputs": dict, "outputs": dict, "platforms": list,
                      "calling_convention_version": int}


class BundleError(ValueError):
  """A bundle that must not be run: the message names the file and the problem."""


def sha256_file(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(1 << 20), b""):
      h.update(chunk)
  return h.hexdigest()


def canonical_manifest_digest(manifest: dict) -> str:
  """SHA-256 of the manifest's content (sorted keys, no whitespace), without its own `manifest_sha256`."""
  body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
  return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def version_tuple(v: str) -> tuple[int, ...]:
  return tuple(int(x) for x in re.findall(r"\d+", v)[:3])


def spec(x) -> dict:
  return {"shape": [int(d) if isinstance(d, (int, np.integer)) else str(d) for d in x.shape],
          "dtype": str(np.dtype(x.dtype))}


def path_name(path) -> str:
  """A pytree path (jax.tree_util's key entries) as a stable name: dict keys and sequence indices joined by "/".
  The entries are read by their fields (DictKey.key, SequenceKey.idx, GetAttrKey.name), so this module needs
  no jax."""
  parts = []
  for p in path:
    if hasattr(p, "key"):
      parts.append(str(p.key))
    elif hasattr(p, "idx"):
      parts.append(str(p.idx))
    elif hasattr(p, "name"):
      if p.name != "value":       # an nnx.Variable's payload: not part of the name
        parts.append(p.name)
    else:
      parts.append(str(p))
  return "/".join(parts)


def named_specs(leaves_with_paths) -> dict:
  """{name: {shape, dtype}} of `jax.tree_util.tree_flatten_with_path(tree)[0]` (the manifest's `inputs` /
  `outputs`)."""
  return {path_name(path): spec(leaf) for path, leaf in leaves_with_paths}


# ------------------------------------------------------------------------------------------- checks
def read_manifest(bundle_dir: str) -> dict:
  path = os.path.join(bundle_dir, MANIFEST_FILE)
  if not os.path.isfile(path):
    raise BundleError(f"{path}: missing (not a bundle directory, or the export did not finish)")
  try:
    with open(path, encoding="utf-8") as f:
      manifest = json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise BundleError(f"{path}: not valid JSON ({e}): the manifest is corrupted or was edited") from None
  if not isinstance(manifest, dict):
    raise BundleError(f"{path}: the manifest must be a JSON object")
  for key, typ in _REQUIRED.items():
    if key not in manifest:
      raise BundleError(f"{path}: missing key {key!r}")
    if not isinstance(manifest[key], typ) or (typ is int and isinstance(manifest[key], bool)):
      raise BundleError(f"{path}: {key!r} must be {typ.__name__}, got {type(manifest[key]).__name__}")
  if manifest["format"] != BUNDLE_FORMAT:
    raise BundleError(f"{path}: format {manifest['format']!r} is not {BUNDLE_FORMAT!r}")
  if manifest["format_version"] != BUNDLE_FORMAT_VERSION:
    raise BundleError(f"{path}: bundle format version {manifest['format_version']}, this runtime reads "
                      f"version {BUNDLE_FORMAT_VERSION}; re-export the run with a matching broncho")
  if canonical_manifest_digest(manifest) != manifest["manifest_sha256"]:
    raise BundleError(f"{path}: content does not match its manifest_sha256: the manifest was modified "
                      f"after export")
  for name, entry in manifest["functions"].items():
    for key, typ in _FUNCTION_REQUIRED.items():
      if not isinstance(entry, dict) or not isinstance(entry.get(key), typ):
        raise BundleError(f"{path}: functions.{name}.{key} missing or not {typ.__name__}")
      if key in ("file", "weights") and entry[key] not in manifest["files"]:
        raise BundleError(f"{path}: functions.{name}.{key} = {entry[key]!r} is not among the hashed files")
  if manifest["policy"] not in manifest["functions"]:
    raise BundleError(f"{path}: policy function {manifest['policy']!r} is not in 'functions'")
  return manifest


def check_manifest_fields(bundle_dir: str, manifest: dict) -> None:
  """What the types alone do not catch, checked before anything is loaded."""
  path = os.path.join(bundle_dir, MANIFEST_FILE)
  # The logits are indexed by the action enum: names in another order (or other names) of the same count
  # would fly the wrong motions (LEFT and RIGHT swapped: the mirrored path).
  if manifest["actions"] != A.action_names():
    raise BundleError(f"{path}: 'actions' {manifest['actions']} is not this runtime's action enum "
                      f"{A.action_names()} (broncho_jax/actions.py), in that order")
  # The compatibility policy compares version numbers: without one it cannot be applied at all.
  if not re.match(r"\d+\.\d+", manifest["jax_version"]):
    raise BundleError(f"{path}: 'jax_version' {manifest['jax_version']!r} is not a version (e.g. \"0.4.30\"): "
                      f"the jax compatibility policy cannot be checked; re-export the bundle")
  # The loop keeps context_size + 1 frames and the critic is warmed up for each history length.
  size = manifest["context_size"]
  if not 1 <= size <= MAX_CONTEXT_SIZE:
    raise BundleError(f"{path}: 'context_size' {size} must be a small positive int (1..{MAX_CONTEXT_SIZE})")


def verify_files(bundle_dir: str, manifest: dict) -> None:
  for name, digest in manifest["files"].items():
    if os.path.basename(name) != name or name in (".", "..", MANIFEST_FILE):
      raise BundleError(f"{bundle_dir}/{MANIFEST_FILE}: file name {name!r} must be a plain name in the bundle")
    path = os.path.join(bundle_dir, name)
    if not os.path.isfile(path):
      raise BundleError(f"{path}: listed in the manifest but missing")
    actual = sha256_file(path)
    if actual != digest:
      raise BundleError(f"{path}: SHA-256 {actual[:16]}... does not match the manifest's {str(digest)[:16]}...: "
                        f"the file was modified or corrupted after export")


def load_npz(path: str) -> dict[str, np.ndarray]:
  """Arrays of an .npz without unpickling anything (object arrays are refused)."""
  # Truncated or corrupted archives are named here (zipfile's own BadZipFile says nothing about which file);
  # a file that is not an archive at all is tested first, since np.load would read it as a pickle.
  if not zipfile.is_zipfile(path):
    raise BundleError(f"{path}: not a readable .npz (not a zip archive: truncated or corrupted)")
  try:
    with np.load(path, allow_pickle=False) as z:
      return {k: z[k] for k in z.files}
  except ValueError as e:
    raise BundleError(f"{path}: holds something other than plain arrays ({e})") from None
  except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
    raise BundleError(f"{path}: not a readable .npz ({type(e).__name__}: {e})") from None
