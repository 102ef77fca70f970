"""Export: the bundle's step equals the training-side model on the same inputs; the manifest says what it holds."""
import dataclasses
import hashlib
import os

import jax
import ml_collections
import numpy as np
import pytest
from flax import nnx

from broncho_jax import actions as A, configs, export
from broncho_jax.train import restore
from broncho_jax.models import gnm, policy_step as PS, reactive
from broncho_jax.runtime import bundle as bundle_lib
from tests.model_helpers import assert_input_dependent, calibrate_bn
from tests.runtime.conftest import frames, read_manifest


def _episode(n=5, seed=1):
  obs = frames(n, seed)
  goals = frames(2, seed + 1)
  goal_of = [0, 0, 1, 1, 1][:n]    # the subgoal switches at t=2
  return obs, goals, goal_of


def _steps_beside_stream_step(bundle, params):
  """Flies `_episode()` through `bundle` and `PS.stream_step(params)` side by side, asserting every step's
  logits and top-k equal; yields (frame history (2, H, W, 3), goal, goal_changed, the bundle's logits)."""
  state = PS.init_stream_state(params)
  obs, goals, goal_of = _episode()
  bundle.policy.reset()
  for t in range(len(obs)):
    changed = t == 0 or goal_of[t] != goal_of[t - 1]
    goal = goals[goal_of[t]]
    got, got_topk = bundle.policy.step(obs[t], goal, changed)
    ref, ref_topk, state = PS.stream_step(params, state, obs[t][None], goal[None], np.asarray([changed]))
    np.testing.assert_allclose(got, np.asarray(ref[0]), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got_topk, np.asarray(ref_topk[0]))
    yield np.stack([obs[max(t - 1, 0)], obs[t]]), goal, changed, got


def test_exported_step_equals_training_model_through_a_goal_change(tiny_run, tiny_bundle):
  config, task, model = restore.load_run(tiny_run)
  full_forward = nnx.jit(lambda m, batch: task.logits(m, batch))
  seen = []
  for hist, goal, _, got in _steps_beside_stream_step(bundle_lib.load_bundle(tiny_bundle), PS.stream_params(model)):
    # The unfolded training model's own forward (BatchNorm with running statistics, history padded by
    # repeating the first frame), as the trainer evaluates it.
    full = full_forward(model, {"obs": hist[None], "goal": goal[None]})
    np.testing.assert_allclose(got, np.asarray(full[0]), rtol=1e-4, atol=1e-4)
    seen.append(got)
  # Not a vacuous comparison: the logits respond to the frames.
  assert np.ptp(np.stack(seen), axis=0).max() > 1e-3


def test_manifest_records_versions_shapes_actions_and_hashes(tiny_run, tiny_bundle):
  m = read_manifest(tiny_bundle)
  assert m["format"] == "broncho-bundle" and m["format_version"] == 1
  assert m["jax_version"] == jax.__version__
  assert m["actions"] == [a.name.lower() for a in A.Action]
  assert m["image_shape"] == [64, 85, 3] and m["fusion"] == "late" and m["context_size"] == 1
  assert m["config"]["task"] == "reactive" and m["source"]["checkpoint_step"] == 4
  fn = m["functions"]["policy_step"]
  assert fn["inputs"]["frame"] == {"shape": [1, 64, 85, 3], "dtype": "uint8"}
  assert fn["outputs"]["logits"] == {"shape": [1, 7], "dtype": "float32"}
  assert fn["outputs"]["topk"] == {"shape": [1, 5], "dtype": "int32"}
  assert set(os.listdir(tiny_bundle)) == set(m["files"]) | {"manifest.json"}
  for name, digest in m["files"].items():
    with open(os.path.join(tiny_bundle, name), "rb") as f:
      assert hashlib.sha256(f.read()).hexdigest() == digest
  # Weights are arguments of the exported function, not constants inside it.
  with open(os.path.join(tiny_bundle, "policy_step.jaxexport"), "rb") as f:
    exported = jax.export.deserialize(bytearray(f.read()))
  with np.load(os.path.join(tiny_bundle, "policy_step.weights.npz")) as z:
    n_weights = len(z.files)
  assert n_weights == fn["num_weights"] > 100
  assert len(exported.in_avals) == n_weights + 4 + 3      # weights, 4 state arrays, frame, goal, goal_changed


def test_early_fusion_and_symbolic_batch(tmp_path):
  """Early fusion (goal encoder sees the frame: nothing cached) exported with a symbolic batch, run at B=3."""
  cfg = configs.load_config("experiments/reactive.py:tiny,fusion=early")
  model = reactive.ReactiveAgent(reactive.ReactiveConfig.from_dict(cfg.model.to_dict()), rngs=nnx.Rngs(3))
  calibrate_bn(model, np.stack([frames(4, 11), frames(4, 12)], 1), frames(4, 13))
  out = str(tmp_path / "early")
  man = export.export_bundle("", out, model=model, config=cfg, batch_size="b")
  assert man["functions"]["policy_step"]["inputs"]["frame"]["shape"][0] == "b"
  with open(os.path.join(out, "policy_step.jaxexport"), "rb") as f:
    exported = jax.export.deserialize(bytearray(f.read()))
  weights = bundle_lib.load_npz(os.path.join(out, "policy_step.weights.npz"))
  params = PS.stream_params(model)
  state = PS.init_stream_state(params, batch_size=3)
  obs, goals = frames(3, 5), frames(3, 6)
  logits, topk, _ = exported.call(weights, state._asdict(), obs, goals, np.ones(3, bool))
  ref_logits, ref_topk, _ = PS.stream_step(params, state, obs, goals, np.ones(3, bool))
  assert_input_dependent(ref_logits, atol=1e-5)
  np.testing.assert_allclose(np.asarray(logits), np.asarray(ref_logits), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(topk), np.asarray(ref_topk))
  # The same bundle loads in the runtime and steps at batch 1.
  b = bundle_lib.load_bundle(out)
  got, _ = b.policy.step(obs[0], goals[0], True)
  np.testing.assert_allclose(got, np.asarray(ref_logits[0]), rtol=1e-5, atol=1e-5)


def test_gnm_history_step_export(tmp_path):
  """GNM (raw-frame history, no embedding cache) exports as a 'history' step equal to `history_step`."""
  model = gnm.GNM(gnm.gnm_config("tiny"), rngs=nnx.Rngs(0))
  model.eval()
  cfg = ml_collections.ConfigDict({"task": "gnm", "model": dataclasses.asdict(gnm.gnm_config("tiny"))})
  out = str(tmp_path / "gnm")
  man = export.export_bundle("", out, model=model, config=cfg)
  assert man["kind"] == "history" and man["fusion"] is None
  b = bundle_lib.load_bundle(out)
  params = PS.stream_params(model)
  state = PS.init_history_state(params)
  obs, goal = frames(3, 9), frames(1, 10)[0]
  seen = []
  for t in range(3):
    got, got_topk = b.policy.step(obs[t], goal, t == 0)
    ref, ref_topk, state = PS.history_step(params, state, obs[t][None], goal[None])
    np.testing.assert_allclose(got, np.asarray(ref[0]), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got_topk, np.asarray(ref_topk[0]))
    seen.append(got)
  assert_input_dependent(seen, atol=1e-5)


def test_export_refuses_an_unknown_task_and_an_existing_bundle(tiny_run, tiny_bundle, tmp_path):
  config, _, model = restore.load_run(tiny_run)
  bad = ml_collections.ConfigDict(config.to_dict())
  bad.task = "vae"
  with pytest.raises(ValueError, match="task 'vae' has no policy export"):
    export.export_bundle("", str(tmp_path / "x"), model=model, config=bad)
  with pytest.raises(FileExistsError, match="a bundle is already there"):
    export.export_bundle(tiny_run, tiny_bundle)


def test_int8_bundle_runs_the_quantized_step_close_to_float32(tiny_run, tiny_bundle, tmp_path):
  """`quantize="int8"` stores the chosen kernels as int8 in the bundle; the runtime runs them as the
  quantized stream step does, and the logits stay near the float32 bundle's."""
  out = str(tmp_path / "int8")
  man = export.export_bundle(tiny_run, out, quantize="int8")
  assert man["quantize"] == "int8" and read_manifest(tiny_bundle)["quantize"] == "float32"
  _, _, model = restore.load_run(tiny_run)
  params = PS.quantized_params(model, "int8")
  quantized = {n for n, w in export.split_weights(params)[1].items() if w.dtype == np.int8}
  weights = bundle_lib.load_npz(os.path.join(out, "policy_step.weights.npz"))
  assert quantized and {n for n, w in weights.items() if w.dtype == np.int8} == quantized
  assert (os.path.getsize(os.path.join(out, "policy_step.weights.npz"))
          < 0.7 * os.path.getsize(os.path.join(tiny_bundle, "policy_step.weights.npz")))
  b32 = bundle_lib.load_bundle(tiny_bundle)
  for hist, goal, changed, got in _steps_beside_stream_step(bundle_lib.load_bundle(out), params):
    full, _ = b32.policy.step(hist[-1], goal, changed)
    assert np.abs(got - full).max() <= 0.05 * np.abs(full).max()
    assert not np.array_equal(got, full)      # the int8 kernels are what ran


def test_quantize_names_are_the_same_for_cli_export_and_flight_report():
  from broncho_jax import cli
  parser = cli.build_parser()
  for name in PS.QUANTIZATIONS:
    assert parser.parse_args(["export", "--workdir", "w", "--out", "o", "--quantize", name]).quantize == name
    assert parser.parse_args(["flight-report", "--run", "r", "--quantize", name]).quantize == name
  for args in (["export", "--workdir", "w", "--out", "o"], ["flight-report", "--run", "r"]):
    with pytest.raises(SystemExit):
      parser.parse_args(args + ["--quantize", "int4"])
  tiny = reactive.ReactiveConfig.from_dict(configs.load_config("experiments/reactive.py:tiny").model.to_dict())
  with pytest.raises(ValueError, match="unknown quantization 'int4'"):
    PS.quantized_params(reactive.ReactiveAgent(tiny, rngs=nnx.Rngs(0)), "int4")
