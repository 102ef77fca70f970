"""The world-model critic: one jitted decision from frames to LPIPS scores, equal to the step-by-step
composition, sharing noise across candidates, and the same numbers out of a runtime bundle."""
import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import nnx

from broncho_jax import configs, export
from broncho_jax.models import diffusion
from broncho_jax.agents import critic as critic_lib
from broncho_jax.export import critic as critic_export
from broncho_jax.agents.consensus import Consensus, StrategicProposal
from broncho_jax.models import dit as dit_lib, reactive
from broncho_jax.metrics import lpips as lpips_lib
from broncho_jax.runtime import bundle as bundle_lib

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Rows 0 and 2 are the same sequence: with shared noise they must score the same; rows 1 and 3 are the
# consensus' (llm plan, reactive repeated) pair used in the bundle test.
CANDIDATES = np.asarray([[0, 0], [2, 2], [0, 0], [5, 5]], np.int32)


def _frames(n, seed):
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[:64, :85]
  out = []
  for _ in range(n):
    img = rng.uniform(40, 200) + 60 * np.sin(xx / rng.uniform(3, 12))[..., None] * np.cos(yy / rng.uniform(3, 12))[
        ..., None] + rng.normal(0, 20, (64, 85, 3))
    out.append(np.clip(img, 0, 255).astype(np.uint8))
  return np.stack(out)


@pytest.fixture(scope="module")
def tiny_params():
  vae_cfg = configs.load_config(os.path.join(REPO, "experiments/vae.py:tiny"))
  wm_cfg = configs.load_config(os.path.join(REPO, "experiments/world_model.py:tiny"))
  params = critic_export.params_from_configs(vae_cfg, wm_cfg, seed=0)
  # adaLN-Zero: a fresh DiT predicts exactly zero noise, whatever the actions. Perturb every weight so the
  # rollouts (and the scores) depend on the candidates; otherwise every equality below would be vacuous.
  rng = np.random.default_rng(3)
  dit = jax.tree.map(lambda x: np.asarray(x) + 0.2 * rng.standard_normal(x.shape).astype(np.float32), params.dit)
  return dataclasses.replace(params, dit=dit)


@pytest.fixture(scope="module")
def inputs():
  frames = _frames(4, 1)
  return frames[:3], frames[3]       # history (3 frames, oldest first), target view


@pytest.fixture(scope="module")
def critic(tiny_params):
  return critic_lib.Critic(tiny_params, ddim_steps=2, seed=0)


@pytest.fixture(scope="module")
def reference_scores(critic, inputs):
  return critic(inputs[0], CANDIDATES, inputs[1])


def test_shapes_shared_noise_and_determinism(critic, inputs, reference_scores):
  scores, best = reference_scores
  assert scores.shape == (4,) and scores.dtype == np.float32 and np.all(np.isfinite(scores)) and scores.min() >= 0
  assert isinstance(best, int) and best == int(np.argmin(scores))
  assert scores[0] == scores[2]                       # identical candidates, identical noise: identical scores
  assert abs(scores[0] - scores[1]) > 1e-4 and abs(scores[1] - scores[3]) > 1e-4   # the actions matter
  again, _ = critic(inputs[0], CANDIDATES, inputs[1])
  np.testing.assert_array_equal(again, scores)        # a pure function of its inputs and its fixed key
  other, _ = critic_lib.rank_candidates(critic.params, inputs[0], CANDIDATES, inputs[1], critic_lib.critic_key(1),
                                        ddim_steps=2, clip_x0=None)   # the Critic's static args: no recompile
  assert np.max(np.abs(np.asarray(other) - scores)) > 1e-5   # another key: other noise, other scores


def test_scores_equal_the_step_by_step_composition(tiny_params, inputs, reference_scores):
  """encode (posterior mean) -> DDIM per candidate, alone -> decode the last frame -> LPIPS, by hand."""
  p, (history, target) = tiny_params, inputs
  vae = nnx.merge(p.vae_graphdef, p.vae)
  schedule = diffusion.Schedule(**p.schedule)
  key = critic_lib.critic_key(0)

  @jax.jit
  def one(actions_S):
    z = vae.encode(history[-1:].astype(np.float32) / 255.0)          # context_frames = 1: the current frame
    model_fn = dit_lib.make_model_fn(p.dit_graphdef, p.dit)
    window = diffusion.ddim_sample(model_fn, z[None], actions_S[None], key, schedule, n_future=2, steps=2)
    final = vae.decode(window[:, -1])
    return lpips_lib.lpips_distance(p.lpips, final, target[None].astype(np.float32) / 255.0)[0]

  by_hand = np.asarray([one(c) for c in CANDIDATES])
  np.testing.assert_allclose(reference_scores[0], by_hand, rtol=1e-4, atol=1e-5)


def test_context_window_pads_with_the_oldest_frame():
  h = np.arange(2)[:, None, None, None] * np.ones((2, 1, 1, 3), np.uint8)
  np.testing.assert_array_equal(np.asarray(critic_lib.context_window(h, 3))[:, 0, 0, 0], [0, 0, 1])
  h4 = np.arange(4)[:, None, None, None] * np.ones((4, 1, 1, 3), np.uint8)
  np.testing.assert_array_equal(np.asarray(critic_lib.context_window(h4, 2))[:, 0, 0, 0], [2, 3])


@pytest.mark.parametrize("what, args, match", [
    ("dtype", lambda h, t: (h.astype(np.float32), CANDIDATES, t), "history_frames"),
    ("target", lambda h, t: (h, CANDIDATES, t[:32]), "target_view"),
    ("action", lambda h, t: (h, CANDIDATES + 7, t), "candidates"),
    ("steps", lambda h, t: (h, np.zeros((2, 3), np.int32), t), "candidates"),
])
def test_bad_input_is_a_clear_error(critic, inputs, what, args, match):
  with pytest.raises(ValueError, match=match):
    critic(*args(*inputs))


def test_the_agents_package_loads_without_the_critic_or_flax():
  """The runtime imports `broncho_jax.agents` (preop, LLM, consensus); the critic's decision needs the models
  and flax, so the package must not import it: the runtime runs the critic a bundle exported."""
  code = ("import json, sys; import broncho_jax.agents; a = 'broncho_jax.agents.critic' in sys.modules; "
          "print(json.dumps([a, sorted({m.split('.')[0] for m in sys.modules} & "
          "{'flax', 'optax', 'orbax', 'grain', 'tensorflow_datasets'})]))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert out.returncode == 0, out.stderr[-2000:]
  eager, forbidden = json.loads(out.stdout.strip().splitlines()[-1])
  assert not eager and forbidden == []


def _tiny_policy():
  cfg = configs.load_config(os.path.join(REPO, "experiments/reactive.py:tiny,fusion=late"))
  model = reactive.ReactiveAgent(reactive.ReactiveConfig.from_dict(cfg.model.to_dict()), rngs=nnx.Rngs(0))
  model.eval()
  return model, cfg


def test_exported_critic_equals_the_jitted_one(critic, inputs, reference_scores, tmp_path):
  """Through export_bundle's hook, loaded by the runtime and called by the consensus as it is in the loop:
  2 candidates (llm plan, reactive repeated) and the runtime's history (symbolic shapes in the artifact)."""
  model, cfg = _tiny_policy()
  out = str(tmp_path / "bundle")
  manifest = export.export_bundle("", out, model=model, config=cfg, critic=critic)
  entry = manifest["critic"]
  assert entry["function"] == critic_lib.CRITIC_FUNCTION and entry["lower_is_better"] and entry["steps"] == 2
  assert manifest["functions"][entry["function"]]["inputs"]["candidates"]["shape"] == ["k", 2]
  b = bundle_lib.load_bundle(out)
  history, target = inputs
  cons = Consensus(critic=b.critic, plan_steps=2)
  d = cons.decide([5, 0, 1, 3, 4, 6, 2], 5, StrategicProposal("llm", (2, 2)), history_frames=history,
                  target_view=target)
  assert d.source == "critic" and d.info["candidates"] == [[2, 2], [5, 5]]
  # Candidates are independent given the shared noise: the pair scores as rows 1 and 3 of the jitted call.
  np.testing.assert_allclose(d.info["scores"], reference_scores[0][[1, 3]], rtol=1e-4, atol=1e-5)
  assert d.info["best"] == int(np.argmin(reference_scores[0][[1, 3]]))
  assert d.action == [2, 5][d.info["best"]]


def test_export_critic_adds_to_an_existing_bundle(critic, tmp_path):
  model, cfg = _tiny_policy()
  out = str(tmp_path / "bundle")
  export.export_bundle("", out, model=model, config=cfg)
  assert bundle_lib.load_bundle(out).critic is None
  manifest = critic_export.export_critic(None, "", out, critic=critic)
  b = bundle_lib.load_bundle(out)                         # hashes and digest of the rewritten manifest verify
  assert b.critic is not None and manifest["critic"]["ddim_steps"] == 2
  assert set(b.functions) == {"policy_step", critic_lib.CRITIC_FUNCTION}
  with pytest.raises(FileExistsError):
    critic_export.export_critic(None, "", out, critic=critic)
