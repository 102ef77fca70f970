"""grain pipeline: splits, history windows, mixture weights, resume, flips, determinism, shards, WM windows.

Datasets are tiny and synthetic, built with the real `StepDatasetBuilder`. Each frame encodes where it came
from: red is a horizontal ramp (so a mirror is visible), green the step index, blue the episode index; the
goal's blue is 200 + episode. Executed actions differ from the expert label on every third step, so a
world-model window that took the wrong action field would be caught.
"""
import re

import grain
import numpy as np
import orbax.checkpoint as ocp
import pytest

from broncho_jax.formats.episode import make_episode
from broncho_jax.actions import Action, NUM_ACTIONS
from data_pipeline import augment, pipeline, sources, tfds_io
from broncho_jax.constants import FRAME_HW

H, W = FRAME_HW


class PipelineTestData(tfds_io.StepDatasetBuilder):
  """Synthetic step dataset for the pipeline tests."""


def _episode(ep: int, length: int, trajectory: str, domain: str, rng: np.random.Generator) -> dict:
  ramp = np.broadcast_to((np.arange(W) * 3).astype(np.uint8)[None, :], (H, W))
  img = np.zeros((length, H, W, 3), np.uint8)
  img[..., 0] = ramp
  img[..., 1] = np.arange(length, dtype=np.uint8)[:, None, None]
  img[..., 2] = ep
  goal = img.copy()
  goal[..., 2] = 200 + ep
  action = rng.integers(0, NUM_ACTIONS, length)
  acceptable = np.zeros((length, NUM_ACTIONS), bool)
  acceptable[np.arange(length), action] = True
  acceptable[:, Action.LEFT] = True  # asymmetric sets, so a left/right swap is visible in the bits
  executed = np.where(np.arange(length) % 3 == 2, (action + 1) % NUM_ACTIONS, action)
  return make_episode(img, goal, action, executed_action=executed, acceptable=acceptable,
                      generation=np.arange(length) // 4, subgoal_index=np.arange(length) // 4, domain=domain,
                      trajectory_id=trajectory)


def _build(root, name: str, episodes: list[dict]) -> str:
  cfg = tfds_io.StepBuilderConfig(name=name, episodes_fn=lambda: iter(episodes))
  return tfds_io.build_step_dataset(PipelineTestData, cfg, str(root / name)).data_dir


@pytest.fixture(scope="module")
def data(tmp_path_factory):
  root = tmp_path_factory.mktemp("pipeline")
  rng = np.random.default_rng(0)
  # 12 trajectories of 2 episodes each (an expert flight and a re-flight share a trajectory id).
  main = [_episode(e, 6 + e % 5, f"traj{e // 2}", "phantom", rng) for e in range(24)]
  extra = [_episode(e, 8, f"x{e}", "exvivo", rng) for e in range(4)]
  invivo = [_episode(e, 8, f"v{e}", "invivo", rng) for e in range(4)]
  return {"main": _build(root, "main", main), "main_eps": main,
          "exvivo": _build(root, "exvivo", extra), "invivo": _build(root, "invivo", invivo), "root": root}


def _config(paths_weights, **overrides):
  c = pipeline.default_config()
  c.mixture = [{"name": f"c{j}", "path": p, "weight": w} for j, (p, w) in enumerate(paths_weights)]
  c.batch_size, c.shard_index, c.shard_count, c.read_threads, c.val_fraction = 8, 0, 1, 0, 0.3
  c.update(overrides)
  return c


def _take(it, n):
  return [next(it) for _ in range(n)]


def test_split_is_by_trajectory_and_covers_everything(data):
  ids = [f"t{i}" for i in range(4000)]
  assert abs(np.mean([sources.trajectory_in_val(t, 0.2) for t in ids]) - 0.2) < 0.03
  train = sources.StepSource(data["main"], split="train", val_fraction=0.3)
  val = sources.StepSource(data["main"], split="val", val_fraction=0.3)
  traj = lambda s: {str(r["trajectory_id"]) for r in s.episodes}
  assert traj(train) and traj(val) and not traj(train) & traj(val)
  assert len(traj(train) | traj(val)) == 12
  assert len(train) + len(val) == sum(len(e["action"]) for e in data["main_eps"])
  recs = {train.record_index(i) for i in range(len(train))} | {val.record_index(i) for i in range(len(val))}
  assert recs == set(range(len(train) + len(val)))


def test_history_frames_oldest_first_and_never_cross_episodes(data):
  src = sources.StepSource(data["main"], split="all", history=3)
  eps = data["main_eps"]
  for i in range(len(src)):
    ex = src[i]
    e, s = int(ex["episode_id"]), int(ex["step_index"])
    assert ex["obs"].shape == (4, H, W, 3) and ex["obs"].dtype == np.uint8
    assert (ex["obs"][..., 2] == e).all(), "a history frame came from another episode"
    assert [int(f[0, 0, 1]) for f in ex["obs"]] == [max(s - k, 0) for k in (3, 2, 1, 0)]
    np.testing.assert_array_equal(ex["obs"][-1], eps[e]["observation/image"][s])
    np.testing.assert_array_equal(ex["goal"], eps[e]["observation/goal"][s])
    assert ex["action"] == eps[e]["action"][s] and ex["action"].dtype == np.int32
    np.testing.assert_array_equal(ex["acceptable"], eps[e]["acceptable"][s])
    assert ex["generation"] == s // 4 and ex["domain_id"] == sources.DOMAIN_IDS["phantom"]


def test_world_model_windows_stay_inside_episodes_with_executed_actions(data):
  src = sources.WindowSource(data["main"], split="all", context=2, horizon=3)
  eps = data["main_eps"]
  assert len(src) == sum(max(len(e["action"]) - 5, 0) for e in eps)
  for i in range(len(src)):
    ex = src[i]
    e, s = int(ex["episode_id"]), int(ex["step_index"])
    frames = np.concatenate([ex["context"], ex["future"]])
    assert ex["context"].shape[0] == 3 and ex["future"].shape[0] == 3
    assert (frames[..., 2] == e).all()
    assert [int(f[0, 0, 1]) for f in frames] == list(range(s - 2, s + 4))
    np.testing.assert_array_equal(ex["actions"], eps[e]["executed_action"][s:s + 3])


def test_mixture_weights_are_honoured(data):
  c = _config([(data["main"], 0.6), (data["exvivo"], 0.3), (data["invivo"], 0.1)], batch_size=10)
  c.augment.enabled = False
  ids = np.concatenate([b["source_id"] for b in _take(iter(pipeline.make_pipeline(c)), 30)])
  np.testing.assert_allclose(np.bincount(ids, minlength=3) / len(ids), [0.6, 0.3, 0.1], atol=0.03)
  # An ablation is a config change: weight 0 removes a component.
  c.mixture = [dict(c.mixture[0]), dict(c.mixture[1], weight=0.0)]
  batch = next(iter(pipeline.make_pipeline(c)))
  assert (batch["domain_id"] == sources.DOMAIN_IDS["phantom"]).all()


def test_resume_is_bit_exact_mid_epoch_through_orbax(data, tmp_path):
  c = _config([(data["main"], 0.7), (data["exvivo"], 0.3)], batch_size=6)
  it = iter(pipeline.make_pipeline(c))
  before = _take(it, 7)  # mid-epoch for both components
  with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
    mngr.save(7, args=ocp.args.Composite(dataset=grain.checkpoint.CheckpointSave(it)))
    mngr.wait_until_finished()
    expected = _take(it, 12)
    # The 12 batches after the save carry the exvivo component across an epoch boundary (reshuffle included).
    exvivo_seen = sum(int((b["source_id"] == 1).sum()) for b in before + expected)
    exvivo_len = len(sources.StepSource(data["exvivo"], split="train", val_fraction=0.3))
    assert sum(int((b["source_id"] == 1).sum()) for b in before) < exvivo_len < exvivo_seen
    fresh = iter(pipeline.make_pipeline(c))
    mngr.restore(7, args=ocp.args.Composite(dataset=grain.checkpoint.CheckpointRestore(fresh)))
  _assert_same(expected, _take(fresh, 12))
  # The plain get_state/set_state route a custom trainer would use.
  again = iter(pipeline.make_pipeline(c))
  again.set_state(it.get_state())
  np.testing.assert_array_equal(next(again)["obs"], next(it)["obs"])


def test_augmentation_is_deterministic_by_seed(data):
  def first_batches(seed):
    c = _config([(data["main"], 1.0)], seed=seed)
    return _take(iter(pipeline.make_pipeline(c)), 2)
  a, b, other = first_batches(3), first_batches(3), first_batches(4)
  _assert_same(a, b)
  assert not np.array_equal(a[0]["obs"], other[0]["obs"])


def test_flips_mirror_images_and_swap_labels():
  rng = np.random.default_rng(0)
  ex = {"obs": rng.integers(0, 255, (2, H, W, 3), dtype=np.uint8), "goal": rng.integers(0, 255, (H, W, 3),
        dtype=np.uint8), "action": np.int32(Action.LEFT), "acceptable": augment_bits(Action.LEFT, Action.UP),
        "episode_id": np.int32(0), "step_index": np.int32(0)}
  only_h = augment.AugmentParams(0, 0, 0, 0, 0, 0, 0, hflip_p=1.0)
  out = augment.augment_example(ex, np.random.default_rng(1), only_h)
  np.testing.assert_array_equal(out["obs"], ex["obs"][:, :, ::-1])
  np.testing.assert_array_equal(out["goal"], ex["goal"][:, ::-1])
  assert out["action"] == Action.RIGHT and out["action"].dtype == np.int32
  np.testing.assert_array_equal(out["acceptable"], augment_bits(Action.RIGHT, Action.UP))
  only_v = augment.AugmentParams(0, 0, 0, 0, 0, 0, 0, hflip_p=0.0, vflip_p=1.0)
  out = augment.augment_example(dict(ex, action=np.int32(Action.UP)), np.random.default_rng(1), only_v)
  np.testing.assert_array_equal(out["obs"], ex["obs"][:, ::-1])
  assert out["action"] == Action.DOWN
  np.testing.assert_array_equal(out["acceptable"], augment_bits(Action.LEFT, Action.DOWN))
  # World-model windows: the executed action sequence is relabelled too.
  wm = {"context": ex["obs"], "future": ex["obs"], "actions": np.int32([2, 3, 0, 4])}
  np.testing.assert_array_equal(augment.augment_example(wm, np.random.default_rng(1), only_h)["actions"],
                                [3, 2, 0, 4])


def augment_bits(*actions):
  bits = np.zeros(NUM_ACTIONS, bool)
  bits[list(actions)] = True
  return bits


def test_pipeline_flip_mirrors_frames_and_relabels(data):
  c = _config([(data["main"], 1.0)], batch_size=16)
  c.augment.update(brightness=0.0, contrast=0.0, saturation=0.0, gamma=0.0, rotate_deg=0.0, scale=0.0,
                   translate_px=0.0, hflip_p=1.0)
  batch = next(iter(pipeline.make_pipeline(c)))
  ramp = (np.arange(W) * 3)[::-1]
  assert (batch["obs"][..., 0] == ramp).all() and (batch["goal"][..., 0] == ramp).all()
  # Every stored acceptable set contains LEFT; mirrored, every one contains RIGHT and LEFT only where the
  # stored set had RIGHT (the expert action).
  assert batch["acceptable"][:, Action.RIGHT].all()
  np.testing.assert_array_equal(batch["acceptable"][:, Action.LEFT], batch["action"] == Action.LEFT)


def test_world_model_pipeline_batches(data):
  c = _config([(data["main"], 1.0)], kind="world_model", context=1, horizon=4, batch_size=4)
  batch = next(iter(pipeline.make_pipeline(c)))
  assert batch["context"].shape == (4, 2, H, W, 3) and batch["future"].shape == (4, 4, H, W, 3)
  assert batch["actions"].shape == (4, 4) and batch["actions"].dtype == np.int32


def test_jitter_is_identical_across_history_frames_and_spares_the_goal():
  frame = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
  ex = {"obs": np.stack([frame, frame]), "goal": frame, "action": np.int32(0), "acceptable": augment_bits(0)}
  out = augment.augment_example(ex, np.random.default_rng(5), augment.AugmentParams(hflip_p=0.0))
  assert not np.array_equal(out["obs"][0], frame)
  np.testing.assert_array_equal(out["obs"][0], out["obs"][1])
  np.testing.assert_array_equal(out["goal"], frame)


def test_resize_to_model_size():
  big = np.zeros((2, 128, 170, 3), np.uint8)
  big[:, :, 85:] = 255
  small = augment.fit_model_size(big)
  assert small.shape == (2, H, W, 3) and small[0, 0, 0, 0] == 0 and small[0, 0, -1, 0] == 255


def test_host_shards_are_disjoint_and_cover_the_split(data):
  seen = []
  for shard in range(2):
    c = _config([(data["main"], 1.0)], batch_size=1, num_epochs=1, shard_index=shard, shard_count=2)
    seen.append({(int(b["episode_id"][0]), int(b["step_index"][0])) for b in pipeline.make_pipeline(c)})
  train = sources.StepSource(data["main"], split="train", val_fraction=0.3)
  everything = {(int(train[i]["episode_id"]), int(train[i]["step_index"])) for i in range(len(train))}
  assert not seen[0] & seen[1] and seen[0] | seen[1] == everything


def test_eval_pipeline_pads_shards_to_equal_batches(data):
  counts = []
  for shard in range(2):
    c = _config([(data["main"], 1.0), (data["exvivo"], 1.0)], batch_size=4, shard_index=shard, shard_count=2)
    batches = list(pipeline.make_pipeline(c, train=False))
    assert all(b["obs"].shape[0] == 4 for b in batches)
    counts.append((len(batches), int(sum(b["valid"].sum() for b in batches))))
  total = sum(len(pipeline.make_source(c, e["path"], "val")) for e in pipeline.mixture_entries(c))
  assert counts[0][0] == counts[1][0] and counts[0][1] + counts[1][1] == total


def test_corrupt_record_names_the_dataset_and_index(tmp_path, monkeypatch):
  rng = np.random.default_rng(0)
  good_png = tfds_io.encode_png
  calls = []

  def sometimes_broken(image):
    calls.append(1)
    return b"\x89PNG\r\n\x1a\ntruncated" if len(calls) == 7 else good_png(image)  # record 3's image

  monkeypatch.setattr(tfds_io, "encode_png", sometimes_broken)
  path = _build(tmp_path, "corrupt", [_episode(0, 6, "t0", "phantom", rng)])
  monkeypatch.setattr(tfds_io, "encode_png", good_png)
  src = sources.StepSource(path, split="all")
  src[1]
  with pytest.raises(sources.CorruptRecordError, match=re.escape(path) + r".*record 3.*observation/image"):
    src[4]  # its history frame is the broken record


def _assert_same(batches_a, batches_b):
  assert len(batches_a) == len(batches_b)
  for a, b in zip(batches_a, batches_b):
    assert a.keys() == b.keys()
    for k in a:
      np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_worker_processes_give_the_same_batches_and_resume(data):
  """Spawned workers (several seconds to start) change the state layout, never the batches."""
  c = _config([(data["main"], 0.7), (data["exvivo"], 0.3)], batch_size=4)
  single = _take(iter(pipeline.make_pipeline(c)), 8)
  c.workers = 2
  it, resumed = iter(pipeline.make_pipeline(c)), iter(pipeline.make_pipeline(c))
  try:
    got = _take(it, 4)
    state = it.get_state()
    _assert_same(single, got + _take(it, 4))
    resumed.set_state(state)
    _assert_same(single[4:], _take(resumed, 4))
  finally:
    it.close()
    resumed.close()
