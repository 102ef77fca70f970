"""The committed reference agent (bundles/reference/) stays loadable by the thin runtime and behaves as trained.

The bundle is an artefact in the repository: a jax upgrade that broke its deserialisation, or a manifest whose
hashes no longer match its files, must fail here and not on the robot. Behaviour check: in the trachea of the
default phantom (a tree outside its training family) the expert's only acceptable move is forward, and the
agent's choice must be in the expert's acceptable set; the goal changes its logits (it reads the goal).
"""
import os

import numpy as np
import pytest

from broncho_jax import configs
from broncho_jax.runtime.bundle import load_bundle
from broncho_jax.sim import env as env_lib

REFERENCE = configs.project_path("bundles", "reference")


@pytest.mark.skipif(not os.path.isfile(os.path.join(REFERENCE, "manifest.json")), reason="no reference bundle")
def test_reference_bundle_loads_verifies_and_acts_as_the_expert_allows(small_tree):
  bundle = load_bundle(REFERENCE)   # checks every file's SHA-256 and the declared shapes
  assert bundle.manifest["config"]["model"]["encoder"] == "cnn"
  env = env_lib.BronchoEnv(small_tree)
  obs = env.reset("RB4")
  acceptable = np.asarray(env.expert().acceptable, bool)
  policy = bundle.policy
  policy.reset()
  logits, topk = policy.step(obs["image"], obs["goal"], True)
  assert logits.shape == (7,) and acceptable[int(topk[0])], (logits, acceptable)
  policy.reset()
  other, _ = policy.step(obs["image"], np.ascontiguousarray(obs["goal"][:, ::-1]), True)
  assert np.abs(other - logits).max() > 1e-3   # a mirrored subgoal view is another goal: the logits move
