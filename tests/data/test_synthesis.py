"""Synthesis: exploration triplets + a generator -> a readable phantom_synthetic step dataset, labels = executed actions."""
import numpy as np
import pytest
from flax import nnx

from broncho_jax.actions import Action, NUM_ACTIONS
from broncho_jax.models import cyclegan as cg
from broncho_jax.train.tasks import cyclegan as cyclegan_task
from data_pipeline import builders, pipeline, schema, sources, tfds_io
from data_pipeline import synthesis

T = 6
BLOCKED = 3  # in episode 0 the wall blocks step 3's move completely: post = pre, acceptable = {switch}


def _triplet_episode(k: int, rng: np.random.Generator) -> dict:
  frames = rng.integers(0, 256, (T + 1,) + schema.IMAGE_SHAPE, dtype=np.uint8)
  actions = rng.choice([Action.FORWARD, Action.LEFT, Action.UP, Action.BACKWARD], T).astype(np.int64)
  acceptable = np.zeros((T, NUM_ACTIONS), bool)
  acceptable[np.arange(T), actions] = True
  if k == 0:
    frames[BLOCKED + 1] = frames[BLOCKED]
    acceptable[BLOCKED] = np.eye(NUM_ACTIONS, dtype=bool)[Action.SWITCH]
  first, last = np.zeros(T, bool), np.zeros(T, bool)
  first[0], last[-1] = True, True
  poses = np.concatenate([rng.normal(size=(T + 1, 3)), np.tile([1.0, 0, 0, 0], (T + 1, 1))], 1).astype(np.float32)
  return {"pre/image": frames[:-1], "post/image": frames[1:], "pre/pose": poses[:-1], "post/pose": poses[1:],
          "action": actions, "acceptable": acceptable, "contact": np.arange(T) == BLOCKED,
          "limited": np.zeros(T, bool), "generation": np.arange(T, dtype=np.int64) % 3, "is_first": first,
          "is_last": last, "domain": "phantom", "tree_id": "phantom-s0", "target": "RB1",
          "trajectory_id": f"exploration/phantom-s0/test-{k}", "source": "exploration"}


@pytest.fixture(scope="module")
def explore(tmp_path_factory):
  rng = np.random.default_rng(0)
  episodes = [_triplet_episode(k, rng) for k in range(2)]
  data_dir = str(tmp_path_factory.mktemp("explore"))
  config = tfds_io.StepBuilderConfig(name="phantom-scale0p001-seed0", episodes_fn=lambda: iter(episodes))
  builder = tfds_io.build_step_dataset(builders.ExplorationTriplets, config, data_dir)
  return builder.data_dir, episodes


@pytest.fixture(scope="module")
def synthetic(explore, tmp_path_factory):
  path, episodes = explore
  model = cg.CycleGAN(cg.cyclegan_config("tiny"), rngs=nnx.Rngs(0))
  translate = cyclegan_task.make_translate_fn(model)  # the real jitted G_rv path, untrained
  out_dir = str(tmp_path_factory.mktemp("synthetic"))
  res = synthesis.synthesize(path, translate, out_dir, "test", batch_size=4, progress=False)
  return res, translate, episodes, out_dir


def test_synthesis_writes_one_instance_per_unblocked_triplet(synthetic):
  res, _, episodes, _ = synthetic
  assert res["instances"] == 2 * T - 1 and res["dropped_blocked"] == 1
  assert res["episodes"] == 3  # episode 0 is cut at its blocked step: steps 0-2 and 4-5
  table = tfds_io.open_step_dataset(res["path"])[1]
  assert [r["length"] for r in table] == [BLOCKED, T - BLOCKED - 1, T]
  assert {r["domain"] for r in table} == {"phantom_synthetic"}
  # The pieces of one rollout share its trajectory id: one side of every split.
  assert table[0]["trajectory_id"] == table[1]["trajectory_id"] != table[2]["trajectory_id"]


def test_records_hold_pre_frame_translated_post_frame_and_executed_action(synthetic):
  res, translate, episodes, _ = synthetic
  src = sources.StepSource(res["path"], history=1)
  kept = [(k, t) for k in range(2) for t in range(T) if not (k == 0 and t == BLOCKED)]
  assert len(src) == len(kept)
  posts = np.stack([episodes[k]["post/image"][t] for k, t in kept])
  goals = np.asarray(translate(posts))
  for i, (k, t) in enumerate(kept):
    ex = src[i]
    ep = episodes[k]
    assert int(ex["action"]) == int(ep["action"][t])               # the label is the executed action
    np.testing.assert_array_equal(ex["acceptable"], ep["acceptable"][t])
    np.testing.assert_array_equal(ex["obs"][-1], ep["pre/image"][t])
    np.testing.assert_array_equal(ex["goal"], goals[i])            # G_rv of the post frame
    assert int(ex["domain_id"]) == sources.DOMAIN_IDS["phantom_synthetic"]
  # After the cut the history restarts: step 4 of episode 0 does not see the blocked step's frame.
  first_after_cut = src[BLOCKED]
  np.testing.assert_array_equal(first_after_cut["obs"][0], first_after_cut["obs"][1])


def test_synthetic_dataset_mixes_into_the_policy_pipeline(synthetic, explore):
  res, *_ = synthetic
  cfg = pipeline.default_config()
  cfg.mixture = [{"name": "phantom_synthetic", "path": res["path"], "weight": 1.0}]
  cfg.batch_size, cfg.shard_index, cfg.shard_count, cfg.read_threads = 4, 0, 1, 1
  batch = next(iter(pipeline.make_pipeline(cfg, train=True, split="all")))
  assert batch["obs"].shape == (4, 2) + schema.IMAGE_SHAPE
  assert (batch["domain_id"] == sources.DOMAIN_IDS["phantom_synthetic"]).all()


def test_synthesis_reuses_a_complete_dataset_and_rejects_wrong_inputs(synthetic, explore, tmp_path):
  res, translate, _, out_dir = synthetic
  again = synthesis.synthesize(explore[0], translate, out_dir, "test", progress=False)
  assert again["reused"] and again["path"] == res["path"] and again["instances"] == res["instances"]
  with pytest.raises(ValueError, match="not an exploration-triplet dataset"):
    synthesis.synthesize(res["path"], translate, str(tmp_path), "x", progress=False)
  with pytest.raises(ValueError, match="translate returned"):
    synthesis.synthesize(explore[0], lambda x: x[:, :8], str(tmp_path), "y", batch_size=4, progress=False)


def test_ablation_arms_add_the_synthetic_then_the_ex_vivo_component(tmp_path):
  from broncho_jax import configs
  names = {}
  for arm in ("manual", "synthetic", "exvivo"):
    c = configs.load_config(f"experiments/ablation_data_scaling.py:{arm},data_dir={tmp_path},synthetic=/syn")
    names[arm] = [e["name"] for e in c.input.mixture]
    assert sorted(c.evals) == ["invivo_heldout", "phantom_heldout"] and c.task == "reactive"
  assert names == {"manual": ["phantom_manual"], "synthetic": ["phantom_manual", "phantom_synthetic"],
                   "exvivo": ["phantom_manual", "phantom_synthetic", "exvivo"]}
  with pytest.raises(ValueError, match="synthetic dataset path"):
    configs.load_config(f"experiments/ablation_data_scaling.py:synthetic,data_dir={tmp_path}")
