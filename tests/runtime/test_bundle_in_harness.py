"""The closed-loop harness flies exported bundles (`reactive=`/`gnm=` may name a bundle directory): the runtime's
own Policy.step, one stream state per scope, gives the same flights as the run it was exported from."""
import numpy as np

from broncho_jax.eval import closed_loop, policies


def test_a_bundle_flies_the_trials_its_run_flies(tiny_run, tiny_bundle, small_tree):
  assert policies.is_bundle_dir(tiny_bundle) and not policies.is_bundle_dir(tiny_run)
  flown = {}
  for name, source in (("run", tiny_run), ("bundle", tiny_bundle)):
    policy, history = policies.greedy_policy(source)
    results = closed_loop.run_trials(small_tree, ["RB1", "LB10"], policy, history=history, max_steps=16, seed=0)
    flown[name] = [(r.target, r.actions, r.max_generation, np.asarray(r.action_log).tolist(),
                    np.round(r.endpoint, 3).tolist()) for r in results]
  assert flown["bundle"] == flown["run"], flown


def test_bundle_logits_keep_one_stream_per_scope(tiny_run, tiny_bundle):
  """Two scopes fed different frames in one batch get what each would get alone (no state shared between
  rows), and they equal the trained model's full forward over the same history."""
  rng = np.random.default_rng(0)
  frames = rng.integers(0, 255, (3, 2, 64, 85, 3), dtype=np.uint8)   # (steps, scopes, H, W, 3)
  goal = rng.integers(0, 255, (2, 64, 85, 3), dtype=np.uint8)
  batched, alone = policies.BundleLogits(tiny_bundle), [policies.BundleLogits(tiny_bundle) for _ in range(2)]
  full, history = policies.policy_logits(tiny_run)
  for t in range(3):
    idx = [max(t - history + k, 0) for k in range(history + 1)]   # the harness pads with the first frame
    obs = frames[idx].swapaxes(0, 1)                                # (scopes, P+1, H, W, 3)
    got = batched(obs, goal)
    for i in range(2):
      np.testing.assert_allclose(got[i], alone[i](obs[i:i + 1], goal[i:i + 1])[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got, full(obs, goal), rtol=2e-3, atol=2e-3)
  assert not np.allclose(got[0], got[1], atol=1e-4), "the two scopes' logits differ: the test can see a mix-up"


def test_bundle_windows_are_independent_of_the_rows_before_them(tiny_run, tiny_bundle):
  """Offline sets (decisions, benchmark records) are independent windows: the bundle's logits of each equal
  the run's full forward over that window, in whatever order the rows come (the stream would instead carry
  the previous row's frame in as context)."""
  rng = np.random.default_rng(1)
  full, history = policies.window_logits(tiny_run)
  windows, p = policies.window_logits(tiny_bundle)
  assert p == history >= 1
  obs = rng.integers(0, 255, (3, history + 1, 64, 85, 3), dtype=np.uint8)
  goal = rng.integers(0, 255, (3, 64, 85, 3), dtype=np.uint8)
  want = full(obs, goal)
  np.testing.assert_allclose(windows(obs, goal), want, rtol=2e-3, atol=2e-3)
  order = [2, 0, 1]
  np.testing.assert_allclose(windows(obs[order], goal[order]), want[order], rtol=2e-3, atol=2e-3)
  streamed = policies.BundleLogits(tiny_bundle)
  streamed(obs[:1], goal[:1])
  assert not np.allclose(streamed(obs[1:2], goal[1:2])[0], want[1], atol=2e-3), "the stream carries row 0 in"
