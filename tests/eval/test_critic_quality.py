"""The critic-quality evaluation end to end on the held-out phantom (tiny variant, untrained critic), the
decision set's construction, and the critic's DDPM path against an independent route to the same chain."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from broncho_jax import configs
from broncho_jax.actions import Action
from broncho_jax.agents import critic as critic_lib
from broncho_jax.eval import critic_quality, decision_ceiling, decision_set as ds_lib
from broncho_jax.export import critic as critic_export
from broncho_jax.metrics import lpips as lpips_lib
from broncho_jax.models import diffusion, dit as dit_lib, warp_prior


@pytest.fixture(scope="module")
def config():
  return configs.load_config("experiments/critic_quality.py:tiny")


@pytest.fixture(scope="module")
def flown(config):
  return critic_quality.fly(config)


def test_decisions_have_one_acceptable_candidate_and_forward_half_the_time(flown):
  ds = ds_lib.draw_decisions(flown, 8, seed=3, history=1)
  rows = np.arange(len(ds))
  ok = ds.acceptable[rows[:, None], ds.candidates]                       # (N, 2) acceptability of each column
  assert np.all(ok.sum(1) == 1) and np.all(ok[rows, ds.good])
  assert np.all((ds.candidates == int(Action.FORWARD)).sum(1) == 1)
  assert ds.forward_good().mean() == 0.5
  assert ds_lib.accuracy(ds, ds_lib.always_forward_picks(ds))["accuracy"] == 0.5
  assert ds.categories.any(1).all()
  assert ds.history.shape == (8, 2, 64, 85, 3) and ds.goal.shape == (8, 64, 85, 3) and ds.history.dtype == np.uint8
  assert ds_lib.accuracy(ds, ds.good)["accuracy"] == 1.0 and ds_lib.accuracy(ds, 1 - ds.good)["accuracy"] == 0.0
  with pytest.raises(ValueError):
    ds_lib.draw_decisions(flown, 7)


def test_candidate_order_is_shuffled(flown):
  ds = ds_lib.draw_decisions(flown, 16, seed=0)
  assert 0 < ds.good.mean() < 1


def test_preference_picks_take_the_higher_logit_of_the_two_candidates():
  logits = np.asarray([[5.0, 0, 1, 2, 0, 0, 9], [0.0, 0, 3, 1, 0, 0, 9]])   # switch (9) is no candidate
  assert critic_quality.preference_picks(logits, np.asarray([[3, 0], [0, 2]])).tolist() == [1, 1]


def test_state_categories_on_a_hand_made_record():
  rec = {"valid": np.ones((1, 10), bool), "branch": np.asarray([[0] * 5 + [1] * 5]),
         "perturbed": np.zeros((1, 10), bool)}
  rec["perturbed"][0, 1] = True
  clear = np.ones((1, 10), bool)
  clear[0, 8] = False
  cats = ds_lib.state_categories(rec, clear, bifurcation_steps=1)
  assert np.flatnonzero(cats[0, :, 0]).tolist() == [4, 5, 6]     # the crossing at step 5, +-1
  assert np.flatnonzero(cats[0, :, 1]).tolist() == [8]
  assert np.flatnonzero(cats[0, :, 2]).tolist() == [2, 3]        # two steps after the perturbed step 1


def test_critic_quality_json_end_to_end(config, flown, tmp_path):
  res = critic_quality.run(config, str(tmp_path), flown=flown)
  on_disk = json.load(open(tmp_path / critic_quality.RESULT_FILE))
  assert on_disk["decisions"]["n"] == res["decisions"]["n"] == config.decisions.n
  roll = on_disk["rollout"]
  for name in ("model", "copy_last", "shift_last"):
    assert {"lpips", "ssim", "psnr", "by_horizon", "by_action"} <= set(roll[name])
    assert set(roll[name]["by_horizon"]) == {"1", "2"}
  # Knowing the motion helps on bends (the homography is exact for a rotation): measured, so it can fail.
  for a in ("left", "right", "up", "down"):
    assert roll["shift_last"]["by_action"][a]["lpips"] < roll["copy_last"]["by_action"][a]["lpips"]
  dec = on_disk["decisions"]
  assert dec["always_forward"] == 0.5 and dec["random"] == 0.5 and 0.0 <= dec["critic"] <= 1.0
  assert dec["reactive_top1"] is None
  # The ceilings: the rule on true futures and on shift_last, per plan and source, every horizon's rule.
  assert 0.0 <= dec["true_future"] <= 1.0 and 0.0 <= dec["shift_last"] <= 1.0
  rules = dec["ceilings"]["rules"]
  assert set(rules) == {"held"} and set(rules["held"]) == set(decision_ceiling.SOURCES)
  assert dec["true_future"] == rules["held"]["true_future"]["final_lpips"]["accuracy"]
  assert {"lpips_at_1", "lpips_at_2", "min_lpips", "final_ssim"} <= set(rules["held"]["shift_last"])
  agree = on_disk["ddim_agreement"]
  assert agree["default"] in (1, 2) and all(0.0 <= agree[k] <= 1.0 for k in ("1", "2"))
  assert on_disk["weights"] == "random init"
  assert os.path.getsize(tmp_path / critic_quality.GRID_FILE) > 1000


def test_candidate_futures_follow_the_scope_kinematics(flown):
  """Bends rotate the tip in place (R0 @ R_bend^k, sim/kinematics.py's composition on the right); in a
  then_forward plan the advances after the bend go along the bent optical axis, at most 2 mm a step."""
  ds = ds_lib.draw_decisions(flown, 8, seed=2)
  held = decision_ceiling.candidate_plans(ds.candidates, 3, "held")
  then = decision_ceiling.candidate_plans(ds.candidates, 3, "then_forward")
  assert (held == ds.candidates[..., None]).all() and (then[..., 0] == ds.candidates).all()
  assert (then[..., 1:] == int(Action.FORWARD)).all()
  pos, rot = decision_ceiling.candidate_poses(flown.env, ds, held)
  tpos, trot = decision_ceiling.candidate_poses(flown.env, ds, then)
  bends = [(i, c) for i in range(len(ds)) for c in range(2) if ds.candidates[i, c] in (2, 3, 4, 5)]
  assert bends
  for i, c in bends:
    a = int(ds.candidates[i, c])
    for k in range(3):
      np.testing.assert_allclose(rot[i, c, k], ds.rotation[i] @ warp_prior.bend_rotation(a, k + 1), atol=1e-4)
      np.testing.assert_allclose(pos[i, c, k], ds.position[i], atol=1e-5)
    step = tpos[i, c, 2] - tpos[i, c, 1]
    assert np.linalg.norm(step) <= 2.0 + 1e-4
    np.testing.assert_allclose(np.cross(step, trot[i, c, 1][:, 2]), 0.0, atol=1e-4)


def _perturbed_tiny_params(lp, timesteps: int = 20):
  vae_cfg, wm_cfg = critic_export.experiment_configs("tiny")
  wm_cfg.diffusion.num_timesteps = timesteps
  params = critic_export.params_from_configs(vae_cfg, wm_cfg, lpips=lp)
  # adaLN-Zero predicts exactly zero noise at init, which would make any two samplers agree: perturb it.
  leaves, tree = jax.tree.flatten(params.dit)
  keys = jax.random.split(jax.random.key(1), len(leaves))
  dit = jax.tree.unflatten(tree, [x + 0.05 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
  return params.__class__(**{**params.__dict__, "dit": dit})


def test_batched_picks_are_the_critics_own_decisions(flown):
  ds = ds_lib.draw_decisions(flown, 6, seed=1)
  critic = critic_lib.Critic(_perturbed_tiny_params(lpips_lib.load_lpips("alex")), ddim_steps=3)
  own = [critic(ds.history[i], np.repeat(ds.candidates[i][:, None], 2, axis=1), ds.goal[i])[1] for i in range(6)]
  assert critic_quality.critic_picks(critic, ds, 2, batch=4).tolist() == own


def test_ddpm_decision_equals_ddim_with_eta_one_over_every_step():
  """sampler='ddpm' is the paper's chain: DDIM with eta=1 over all T steps draws the same noise and is the
  same update (Song et al.), computed here through the other sampler."""
  lp = lpips_lib.load_lpips("alex")
  params = _perturbed_tiny_params(lp)
  rng = np.random.default_rng(0)
  hist = rng.integers(0, 256, (1, 64, 85, 3), dtype=np.uint8)
  target = rng.integers(0, 256, (64, 85, 3), dtype=np.uint8)
  cands = np.asarray([[0, 0], [2, 2], [3, 3]], np.int32)
  key = critic_lib.critic_key(0)
  scores, best = critic_lib.rank_candidates(params, hist, cands, target, key, sampler="ddpm")
  from flax import nnx
  vae = nnx.merge(params.vae_graphdef, params.vae)
  z = vae.encode(jnp.asarray(hist, jnp.float32) / 255.0)
  win = diffusion.sample_candidates(dit_lib.make_model_fn(params.dit_graphdef, params.dit), z, jnp.asarray(cands), key,
                                    diffusion.Schedule(**params.schedule), sampler="ddim", steps=20, eta=1.0)
  ref = lpips_lib.lpips_distance(lp, vae.decode(win[:, -1]), jnp.broadcast_to(jnp.asarray(target, jnp.float32) / 255.0,
                                                                               (3, 64, 85, 3)))
  np.testing.assert_allclose(np.asarray(scores), np.asarray(ref), rtol=1e-3, atol=1e-4)
  assert int(best) == int(np.argmin(np.asarray(ref)))
  ddim, _ = critic_lib.rank_candidates(params, hist, cands, target, key, ddim_steps=4)
  assert not np.allclose(np.asarray(ddim), np.asarray(scores))
  with pytest.raises(ValueError):
    critic_lib.Critic(params, sampler="pndm")


def test_agreement_measures_ddim_against_ddpm_and_ddpm_against_itself_reseeded(monkeypatch):
  """DDPM is stochastic: with `ddpm_reseed` a second chain under the key of seed + 1 says how often its own
  pick flips (here 1 of 4 decisions), beside each DDIM k's agreement with the first chain."""
  import types

  import ml_collections

  from broncho_jax.agents.critic import critic_key
  reseeded = np.asarray(jax.random.key_data(critic_key(8)))
  calls = []

  def fake_picks(critic, ds, horizon, n, *, sampler, ddim_steps=None, plan="held", key=None):
    calls.append((sampler, ddim_steps))
    if sampler == "ddpm":
      again = key is not None and np.array_equal(np.asarray(jax.random.key_data(key)), reseeded)
      return np.array([0, 1, 1, 1] if again else [0, 1, 0, 1])
    return np.array([0, 1, 0, 0] if ddim_steps == 1 else [0, 1, 0, 1])
  monkeypatch.setattr(critic_quality, "critic_picks", fake_picks)
  ds = type("DS", (), {"good": np.array([0, 1, 0, 0]), "__len__": lambda self: 4})()
  critic = types.SimpleNamespace(seed=7)
  cfg = ml_collections.ConfigDict({"n": 4, "ddim_steps": [1, 2], "threshold": 0.95, "ddpm_reseed": True})
  out = critic_quality.agreement_section(critic, ds, 5, cfg)
  assert out["ddpm_reseeded"] == 0.75 and out["ddpm_picks"] == [0, 1, 0, 1] and out["ddpm_accuracy"] == 0.75
  assert out["1"] == 0.75 and out["2"] == 1.0 and out["default"] == 2 and out["meets_threshold"]
  assert calls == [("ddpm", None), ("ddpm", None), ("ddim", 1), ("ddim", 2)]
  cfg.ddpm_reseed = False
  assert "ddpm_reseeded" not in critic_quality.agreement_section(critic, ds, 5, cfg)
