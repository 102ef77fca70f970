"""Bundle verification: a modified, missing, foreign-version or pickle-carrying file is refused, by name."""
import json
import os
import pickle
import shutil

import jax
import numpy as np
import pytest

from broncho_jax.formats import bundle as F
from broncho_jax.runtime import bundle as B


@pytest.fixture
def copy(mem_bundle, tmp_path):
  out = str(tmp_path / "bundle")
  shutil.copytree(mem_bundle, out)
  return out


def _flip(path, offset=None):
  with open(path, "r+b") as f:
    data = bytearray(f.read())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0x01
    f.seek(0)
    f.write(data)


def _rewrite(bundle_dir, edit):
  """Edits the manifest and re-seals it (file hashes and digest recomputed): what an honest re-export with
  other values would produce, so the checks after the integrity checks get exercised."""
  path = os.path.join(bundle_dir, B.MANIFEST_FILE)
  with open(path) as f:
    m = json.load(f)
  edit(m)
  m["files"] = {name: F.sha256_file(os.path.join(bundle_dir, name)) for name in m["files"]}
  m["manifest_sha256"] = F.canonical_manifest_digest(m)
  with open(path, "w") as f:
    json.dump(m, f)


def test_intact_bundle_loads(copy):
  b = B.load_bundle(copy)
  assert b.actions == ["forward", "backward", "left", "right", "up", "down", "switch"]
  assert b.warnings == []


@pytest.mark.parametrize("name", ["policy_step.weights.npz", "policy_step.jaxexport", "initial_state.npz"])
def test_a_flipped_byte_in_any_file_is_named(copy, name):
  _flip(os.path.join(copy, name))
  with pytest.raises(B.BundleError, match=rf"{name}: SHA-256 .* does not match the manifest"):
    B.load_bundle(copy)


def test_an_edited_manifest_value_is_detected(copy):
  path = os.path.join(copy, B.MANIFEST_FILE)
  with open(path) as f:
    text = f.read()
  assert '"fusion": "late"' in text
  with open(path, "w") as f:
    f.write(text.replace('"fusion": "late"', '"fusion": "lbte"'))
  with pytest.raises(B.BundleError, match="does not match its manifest_sha256"):
    B.load_bundle(copy)


@pytest.mark.parametrize("seed", range(6))
def test_a_flipped_byte_anywhere_in_the_manifest_is_refused(copy, seed):
  path = os.path.join(copy, B.MANIFEST_FILE)
  size = os.path.getsize(path)
  _flip(path, int(np.random.default_rng(seed).integers(0, size)))
  with pytest.raises(B.BundleError, match="manifest.json"):
    B.load_bundle(copy)


def test_missing_file_and_missing_manifest(copy):
  os.remove(os.path.join(copy, "initial_state.npz"))
  with pytest.raises(B.BundleError, match="initial_state.npz: listed in the manifest but missing"):
    B.load_bundle(copy)
  os.remove(os.path.join(copy, B.MANIFEST_FILE))
  with pytest.raises(B.BundleError, match="manifest.json: missing"):
    B.load_bundle(copy)


def test_format_version_and_jax_version_policy(copy):
  _rewrite(copy, lambda m: m.update(format_version=2))
  with pytest.raises(B.BundleError, match="bundle format version 2, this runtime reads version 1"):
    B.load_bundle(copy)
  _rewrite(copy, lambda m: m.update(format_version=1, jax_version="99.0.0"))
  with pytest.raises(B.BundleError, match="not forward compatible"):
    B.load_bundle(copy)
  assert "allowed by allow_jax_mismatch" in B.load_bundle(copy, allow_jax_mismatch=True).warnings[0]
  _rewrite(copy, lambda m: m.update(jax_version="0.4.30"))          # older exporter: accepted, noted
  assert "backward compatible" in B.load_bundle(copy).warnings[0]


def test_wrong_platform_and_calling_convention(copy):
  _rewrite(copy, lambda m: m["functions"]["policy_step"].update(platforms=["tpu"]))
  with pytest.raises(B.BundleError, match=r"exported for \['tpu'\], this machine runs cpu"):
    B.load_bundle(copy)
  _rewrite(copy, lambda m: m["functions"]["policy_step"].update(
      platforms=["cpu"], calling_convention_version=jax.export.maximum_supported_calling_convention_version + 1))
  with pytest.raises(B.BundleError, match="calling convention"):
    B.load_bundle(copy)


class _Payload:
  """Unpickling this writes a marker file: proof that a loader unpickled it."""
  marker = ""

  def __reduce__(self):
    return (open, (self.marker, "w"))


def test_pickled_weights_are_refused_without_unpickling(copy, tmp_path):
  marker = str(tmp_path / "unpickled")
  _Payload.marker = marker
  path = os.path.join(copy, "policy_step.weights.npz")
  weights = dict(np.load(path))
  weights["evil"] = np.asarray([_Payload()], dtype=object)
  with open(path, "wb") as f:
    np.savez(f, **weights)
  _rewrite(copy, lambda m: None)
  with pytest.raises(B.BundleError, match="holds something other than plain arrays"):
    B.load_bundle(copy)
  assert not os.path.exists(marker)
  assert pickle.dumps(_Payload())   # the payload is a real pickle (the test would otherwise prove nothing)


def test_weights_of_another_shape_are_refused(copy):
  path = os.path.join(copy, "policy_step.weights.npz")
  weights = dict(np.load(path))
  name = sorted(weights)[0]
  weights[name] = np.zeros(weights[name].shape + (2,), weights[name].dtype)
  np.savez(path, **weights)
  _rewrite(copy, lambda m: None)
  with pytest.raises(B.BundleError, match=rf"policy_step.weights.npz: '{name}' is float32\["):
    B.load_bundle(copy)


def test_declared_shapes_must_match_the_function(copy):
  _rewrite(copy, lambda m: m["functions"]["policy_step"]["inputs"]["frame"].update(shape=[1, 128, 128, 3]))
  with pytest.raises(B.BundleError, match="differ from what the manifest declares"):
    B.load_bundle(copy)
  _rewrite(copy, lambda m: (m["functions"]["policy_step"]["inputs"]["frame"].update(shape=[1, 64, 85, 3]),
                            m.update(image_shape=[128, 128, 3])))
  with pytest.raises(B.BundleError, match=r"image_shape \[128, 128, 3\] but the policy takes uint8\[1, 64, 85, 3\]"):
    B.load_bundle(copy)


NAMES = ["forward", "backward", "left", "right", "up", "down", "switch"]


@pytest.mark.parametrize("actions", [NAMES[::-1], ["forward", "backward", "right", "left", "up", "down", "switch"],
                                     ["forward", "backward", "left", "right", "up", "down", "hover"],
                                     [n.capitalize() for n in NAMES]])
def test_actions_must_be_the_action_enum_in_order(copy, actions):
  """Only the count used to be checked: a manifest with LEFT and RIGHT swapped would fly the mirrored motion."""
  _rewrite(copy, lambda m: m.update(actions=actions))
  with pytest.raises(B.BundleError, match=r"manifest\.json: 'actions' .*\(broncho_jax/actions\.py\)"):
    B.load_bundle(copy)


@pytest.mark.parametrize("version", ["unknown", "", "v", "latest"])
def test_an_unparseable_jax_version_is_refused(copy, version):
  """It used to load with a warning: no version number, so the compatibility policy cannot be applied."""
  _rewrite(copy, lambda m: m.update(jax_version=version))
  with pytest.raises(B.BundleError, match=rf"manifest\.json: 'jax_version' {version!r} is not a version"):
    B.load_bundle(copy)


@pytest.mark.parametrize("size", [-5, 0, 10 ** 6, 1e6, True])
def test_context_size_must_be_a_small_positive_int(copy, size):
  _rewrite(copy, lambda m: m.update(context_size=size))
  with pytest.raises(B.BundleError, match=r"manifest\.json: 'context_size'"):
    B.load_bundle(copy)


@pytest.mark.parametrize("keep", [0, 1, 100, 0.5, 0.999])
def test_a_truncated_weights_file_is_a_bundle_error(copy, keep):
  path = os.path.join(copy, "policy_step.weights.npz")
  with open(path, "rb") as f:
    data = f.read()
  with open(path, "wb") as f:
    f.write(data[:int(keep * len(data)) if isinstance(keep, float) else keep])
  _rewrite(copy, lambda m: None)                 # resealed: the hash check passes, the reader must not crash
  with pytest.raises(B.BundleError, match=r"policy_step\.weights\.npz: not a readable \.npz"):
    B.load_bundle(copy)


def _add_function(bundle_dir, name, arg_names, out_names):
  """Adds a tiny critic-shaped function (symbolic history and candidate counts, as the real critic's export)."""
  import jax.numpy as jnp
  from broncho_jax import export
  m = B.read_manifest(bundle_dir)
  writer = export.BundleWriter(bundle_dir, ("cpu",), overwrite=True)
  writer.functions, writer.files = dict(m["functions"]), list(m["files"])
  n, k = jax.export.symbolic_shape("n, k")

  def fn(w, history, candidates, target):
    scores = w["bias"] + jnp.mean(history.astype(jnp.float32)) * 0 + candidates.sum(-1).astype(jnp.float32) \
        + jnp.mean(target.astype(jnp.float32)) * 0
    return scores, jnp.argmin(scores).astype(jnp.int32)

  args = (jax.ShapeDtypeStruct((n, 64, 85, 3), jnp.uint8), jax.ShapeDtypeStruct((k, 5), jnp.int32),
          jax.ShapeDtypeStruct((64, 85, 3), jnp.uint8))
  writer.export_function(name, fn, args, {"bias": np.zeros((), np.float32)}, arg_names=arg_names,
                         out_names=out_names)
  keep = {k: v for k, v in m.items() if k not in ("format", "format_version", "created", "jax_version",
                                                  "jaxlib_version", "functions", "files", "manifest_sha256")}
  writer.finish({**keep, "critic": {"function": name, "steps": 5}})


def test_a_critic_entry_must_name_a_critic_shaped_function(copy):
  """A critic entry pointing at the wrong function used to load and fail at the first consensus (pytree error)."""
  for function in ("critic_decision", "policy_step"):
    _rewrite(copy, lambda m: m.update(critic={"function": function}))
    with pytest.raises(B.BundleError, match=rf"manifest\.json: critic\.function {function!r}"):
      B.load_bundle(copy)
  _add_function(copy, "critic_decision", ("frames", "actions", "goal"), B.CRITIC_OUTPUTS)   # other names
  with pytest.raises(B.BundleError, match=r"critic\.function 'critic_decision' .*history_frames"):
    B.load_bundle(copy)


def test_a_critic_shaped_function_loads(copy):
  _add_function(copy, "critic_decision", B.CRITIC_ARGS, B.CRITIC_OUTPUTS)
  b = B.load_bundle(copy)
  scores, best = b.critic(np.zeros((3, 64, 85, 3), np.uint8), np.asarray([[1] * 5, [0] * 5], np.int32),
                          np.zeros((64, 85, 3), np.uint8))
  assert np.asarray(scores).tolist() == [5.0, 0.0] and int(best) == 1
