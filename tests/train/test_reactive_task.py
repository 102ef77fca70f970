"""The reactive agent trained end to end through `broncho train`'s code path on tiny simulator datasets."""
import json

import jax
import numpy as np
import optax
import pytest

from broncho_jax import configs
from broncho_jax.train import loop, metrics, state as state_lib, tasks
from data_pipeline import build

SCALE = 0.004


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  d = str(tmp_path_factory.mktemp("data"))
  for name in ("demos_phantom", "benchmark_phantom_heldout"):
    build.build(name, SCALE, d, progress=False)
  return d


def _config(data_dir, **overrides):
  cfg = configs.load_config(f"experiments/reactive.py:tiny,data_dir={data_dir},scale={SCALE}")
  return configs.apply_overrides(cfg, [f"{k}={json.dumps(v)}" for k, v in overrides.items()])


def test_tiny_reactive_run_trains_and_evaluates(data_dir, tmp_path):
  """Long enough to learn something (40 steps; at 20 the cosine schedule has decayed before the head has moved
  and the held-out accuracy can be 0): the loss falls and the held-out benchmark beats a random action."""
  cfg = _config(data_dir, **{"train.steps": 40, "input.batch_size": 8, "opt.lr": 2e-3, "train.log_every": 5,
                             "train.eval_every": 40, "train.ckpt_every": 40})
  # A benchmark that is not built (yet): that eval is skipped with a warning, training and the others go on.
  cfg.evals.unbuilt = {"mixture": [{"name": "benchmark", "path": str(tmp_path / "no_such_dataset"),
                                    "weight": 1.0}], "split": "all", "batch_size": 8}
  res = loop.train(cfg, str(tmp_path / "run"), tasks.get_task("reactive"), progress=False)
  rows = metrics.read_metrics(str(tmp_path / "run"))
  assert not any(k.startswith("eval/unbuilt/") for r in rows for k in r)
  losses = [r["train/loss"] for r in rows if "train/loss" in r]
  assert len(losses) == 8 and losses[0] > 1.8          # ~log(7) untrained (GOLDEN_LOSS below)
  assert losses[-1] < 0.8 * losses[0]                   # measured 1.97 -> 1.20
  ev = [r for r in rows if "eval/phantom_heldout/accuracy" in r][-1]
  assert ev["eval/phantom_heldout/n"] > 0 and 0.1 < ev["eval/phantom_heldout/chance_accuracy"] < 0.5
  assert ev["eval/phantom_heldout/accuracy"] >= ev["eval/phantom_heldout/chance_accuracy"] + 0.25
  assert {"eval/phantom_heldout/accuracy_shuffled_goal", "eval/phantom_heldout/switch_acceptable"} <= set(ev)
  assert int(res["state"].step) == 40


def test_shuffled_goal_accuracy_separates_goal_blind_from_goal_reading_policies():
  """A policy that ignores its goal scores the same with shuffled goals; one that reads it loses accuracy."""
  from broncho_jax.train.tasks.reactive import _shuffled_goal_accuracy
  rng = np.random.default_rng(0)
  n, b = 96, 32
  goal_code = rng.integers(0, 7, n)                       # each instance's goal "says" its action
  goals = np.broadcast_to(goal_code[:, None, None, None], (n, 2, 2, 3)).astype(np.uint8)
  obs = np.zeros((n, 2, 2, 2, 3), np.uint8)
  acceptable = np.eye(7, dtype=bool)[goal_code]
  valid = np.ones(b, bool)
  valid[-3:] = False                                     # padded rows are left out
  kept = [(obs[i:i + b], goals[i:i + b], valid) for i in range(0, n, b)]
  acc = np.concatenate([a[v] for a, v in zip(np.split(acceptable, n // b), [valid] * (n // b))])
  reads_goal = lambda batch: {"pred": batch["goal"][:, 0, 0, 0].astype(np.int64)}   # noqa: E731
  blind = lambda batch: {"pred": np.zeros(len(batch["goal"]), np.int64)}           # noqa: E731
  truth_blind = float(acc[:, 0].mean())
  assert _shuffled_goal_accuracy(blind, kept, acc) == pytest.approx(truth_blind)
  assert _shuffled_goal_accuracy(reads_goal, kept, acc) < 0.5   # 1.0 with its own goals


def test_golden_loss_of_one_tiny_step(data_dir):
  """A fixed batch and seed: the first step's loss is pinned (catches silent changes to model or loss)."""
  task = tasks.get_task("reactive")
  cfg = _config(data_dir)
  graphdef, st = state_lib.init_state(task, cfg, optax.sgd(0.0), seed=0)
  rng = np.random.default_rng(0)
  batch = {"obs": rng.integers(0, 255, (2, 2, 64, 85, 3), dtype=np.uint8),
           "goal": rng.integers(0, 255, (2, 64, 85, 3), dtype=np.uint8),
           "action": np.asarray([0, 3], np.int32), "acceptable": np.eye(7, dtype=bool)[[0, 3]]}
  step = jax.jit(state_lib.make_train_step(task, graphdef, optax.sgd(0.0)))
  _, m = step(st, batch)
  assert float(m["loss"]) == pytest.approx(GOLDEN_LOSS, abs=2e-4)


# Recorded from this implementation (tiny variant, seed 0, the batch above): ~log(7) as an untrained head should.
GOLDEN_LOSS = 1.96962571


def test_class_weighted_loss_matches_sklearn_weighted_log_loss(data_dir):
  """loss.class_weights: the weighted mean of per-sample cross-entropy, as scikit-learn's log_loss with
  sample_weight = w[label]; an unknown length is refused."""
  from flax import nnx
  from sklearn.metrics import log_loss
  weights = [1.0, 1.0, 2.0, 1.0, 1.0, 1.0, 4.0]
  cfg = _config(data_dir, **{"loss.class_weights": weights})
  task = tasks.get_task("reactive")
  model = task.build_model(cfg, nnx.Rngs(0))
  rng = np.random.default_rng(1)
  labels = np.asarray([0, 6, 2, 6, 3], np.int32)
  batch = {"obs": rng.integers(0, 255, (5, 2, 64, 85, 3), dtype=np.uint8),
           "goal": rng.integers(0, 255, (5, 64, 85, 3), dtype=np.uint8),
           "action": labels, "acceptable": np.eye(7, dtype=bool)[labels]}
  graphdef, state = nnx.split(model)

  @jax.jit   # one compiled forward (op by op, the eager EfficientNet took about a minute)
  def loss_and_logits(state, batch):
    m = nnx.merge(graphdef, state)
    return task.loss(m, batch, None, train=False)[0], task.logits(m, batch)

  loss, logits = loss_and_logits(state, batch)
  probs = np.asarray(jax.nn.softmax(logits, -1), np.float64)
  probs /= probs.sum(-1, keepdims=True)   # float32 softmax rows sum to 1 only within ~1e-7
  expected = log_loss(labels, probs, sample_weight=np.asarray(weights)[labels], labels=list(range(7)))
  assert float(loss) == pytest.approx(expected, rel=1e-4)
  with pytest.raises(ValueError, match="class_weights"):
    tasks.get_task("reactive").build_model(_config(data_dir, **{"loss.class_weights": [1.0, 2.0]}), nnx.Rngs(0))


def test_gnm_config_trains_the_baseline_through_the_same_core(data_dir, tmp_path):
  """experiments/gnm.py: the reactive agent's data, loss and benchmark with the GNM network swapped in; the run
  loads back as a GNM for the closed-loop harness."""
  from broncho_jax.train import restore
  from broncho_jax.models import gnm
  cfg = configs.load_config(f"experiments/gnm.py:tiny,data_dir={data_dir},scale={SCALE}")
  assert cfg.task == "gnm" and cfg.model.context_size == cfg.input.history
  loop.train(cfg, str(tmp_path), tasks.get_task("gnm"), progress=False)
  rows = metrics.read_metrics(str(tmp_path))
  assert any("eval/phantom_heldout/accuracy" in r for r in rows)
  _, _, model = restore.load_run(str(tmp_path))
  assert isinstance(model, gnm.GNM)
