"""Auxiliary targets (steps to the subgoal, its pose in the camera frame): derivation from recorded fields, the
mirror that flips apply to them, the masked loss against a hand computation, and a tiny run through the trainer."""
import json

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from broncho_jax import configs
from broncho_jax.actions import Action
from broncho_jax.formats.episode import make_episode
from broncho_jax.constants import FRAME_HW
from broncho_jax.train import loop, metrics, tasks
from data_pipeline import augment, sources, tfds_io
from data_pipeline import sources as aux_targets   # the auxiliary-target helpers live in sources.py

F, S, L = int(Action.FORWARD), int(Action.SWITCH), int(Action.LEFT)


def _pose(position, rotation: Rotation) -> np.ndarray:
  x, y, z, w = rotation.as_quat()          # scipy's scalar-last -> our w, x, y, z
  return np.concatenate([position, [w, x, y, z]]).astype(np.float32)


def test_distance_counts_steps_to_the_first_switch_of_the_same_subgoal_run():
  # subgoal 0: F F S S (a missed switch: the overshoot is labelled switch too); subgoal 1: F L S; subgoal 2: F F
  action = np.array([F, F, S, S, F, L, S, F, F])
  subgoal = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2])
  pose = np.tile(_pose([0, 0, 0], Rotation.identity()), (9, 1))
  distance, _, valid = aux_targets.episode_targets(action, subgoal, pose)
  np.testing.assert_array_equal(valid, [1, 1, 1, 1, 1, 1, 1, 0, 0])   # the last run never switches
  np.testing.assert_array_equal(distance[valid], [2, 1, 0, 0, 2, 1, 0])


def test_pose_target_is_the_switch_pose_in_the_current_camera_frame_as_scipy_computes_it():
  rng = np.random.default_rng(0)
  rots = Rotation.random(3, random_state=1)
  pos = rng.normal(0, 20, (3, 3))
  pose = np.stack([_pose(p, r) for p, r in zip(pos, rots)])
  _, rel, valid = aux_targets.episode_targets(np.array([F, F, S]), np.zeros(3, int), pose)
  assert valid.all()
  for s in range(3):   # reference: scipy's rotations, camera-from-world = R_s^-1
    want_t = rots[s].inv().apply(pos[2] - pos[s])
    want_r = (rots[s].inv() * rots[2]).as_rotvec()
    np.testing.assert_allclose(rel[s, :3], want_t, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(rel[s, 3:], want_r, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(rel[2], 0.0, atol=1e-5)


@pytest.mark.parametrize("horizontal", [True, False])
def test_flip_pose_equals_the_target_of_the_mirrored_world(horizontal):
  """Mirror the world and the camera axis the image flip mirrors (x for horizontal, y for vertical): the target
  computed from those poses must be what flip_pose gives from the original ones."""
  m = np.diag([-1.0, 1, 1]) if horizontal else np.diag([1.0, -1, 1])
  rots = Rotation.random(2, random_state=3)
  pos = np.array([[1.0, 2, 3], [4.0, -2, 9]])
  pose = np.stack([_pose(p, r) for p, r in zip(pos, rots)])
  mirrored = np.stack([_pose(m @ p, Rotation.from_matrix(m @ r.as_matrix() @ m)) for p, r in zip(pos, rots)])
  ref = aux_targets.relative_poses(mirrored[:1], mirrored[1:])[0]
  got = aux_targets.flip_pose(aux_targets.relative_poses(pose[:1], pose[1:])[0], horizontal)
  np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)
  flipped = augment.flip_example({"obs": np.zeros((2, 4, 5, 3), np.uint8), "aux_pose": ref}, horizontal)
  np.testing.assert_allclose(flipped["aux_pose"], aux_targets.flip_pose(ref, horizontal))


def test_aux_loss_matches_a_hand_computed_masked_mse():
  cfg = configs.load_config("experiments/reactive.py:tiny_cpu,data_dir=/nonexistent")
  cfg.model.aux_targets = "distance+pose"
  cfg.loss.aux_distance_weight, cfg.loss.aux_pose_weight = 0.5, 2.0
  cfg.loss.aux_distance_scale, cfg.loss.aux_pose_scale_mm = 10.0, 5.0
  task = tasks.get_task("reactive")
  task.configure_loss(cfg)
  batch = {"aux_distance": jnp.array([10.0, 3.0, 50.0]), "aux_valid": jnp.array([True, True, False]),
           "aux_pose": jnp.array([[5.0, 0, 10, 0.1, 0, 0], [0, -5, 0, 0, 0.2, 0], [9, 9, 9, 9, 9, 9]])}
  outputs = {"distance": jnp.array([[0.0], [0.5], [100.0]]), "pose": jnp.zeros((3, 6))}
  total, parts = task.aux_loss(outputs, batch)
  # By hand. distance: ((0 - 1)^2 + (0.5 - 0.3)^2) / 2 = 0.52; pose rows: (1 + 4 + 0.01) / 6 and (1 + 0.04) / 6.
  mse_d, mse_p = 0.52, ((1 + 4 + 0.01) / 6 + (1 + 0.04) / 6) / 2
  assert float(parts["aux_distance_mse"]) == pytest.approx(mse_d, rel=1e-5)
  assert float(parts["aux_pose_mse"]) == pytest.approx(mse_p, rel=1e-5)
  assert float(total) == pytest.approx(0.5 * mse_d + 2.0 * mse_p, rel=1e-5)


class AuxTestData(tfds_io.StepDatasetBuilder):
  """Synthetic step dataset: one flight of 3 subgoal runs, moving 2 mm forward a step."""


@pytest.fixture(scope="module")
def aux_dataset(tmp_path_factory):
  h, w = FRAME_HW
  eps = []
  for e in range(4):
    t = 12
    img = np.random.default_rng(e).integers(0, 255, (t, h, w, 3), dtype=np.uint8)
    action = np.array([F, F, F, S] * 3)
    subgoal = np.repeat([0, 1, 2], 4)
    pose = np.stack([_pose([0, 0, 2.0 * i], Rotation.identity()) for i in range(t)])
    eps.append(make_episode(img, img[::-1].copy(), action, pose=pose, subgoal_index=subgoal,
                            trajectory_id=f"traj{e}"))
  cfg = tfds_io.StepBuilderConfig(name="aux", episodes_fn=lambda: iter(eps))
  return tfds_io.build_step_dataset(AuxTestData, cfg, str(tmp_path_factory.mktemp("aux"))).data_dir


def test_step_source_reads_the_targets_from_the_built_records(aux_dataset):
  src = sources.StepSource(aux_dataset, aux=True)
  plain = sources.StepSource(aux_dataset)
  assert "aux_distance" not in plain[0]
  ex = [src[i] for i in range(12)]
  np.testing.assert_array_equal([e["aux_distance"] for e in ex], [3, 2, 1, 0] * 3)
  # 2 mm a step along the optical axis: the switch pose is 2 * distance mm straight ahead.
  np.testing.assert_allclose([e["aux_pose"][2] for e in ex], [6, 4, 2, 0] * 3, atol=1e-5)
  assert all(e["aux_valid"] for e in ex)


def test_tiny_run_with_aux_heads_trains_and_the_bundle_view_stays_seven_logits(aux_dataset, tmp_path):
  cfg = configs.load_config("experiments/reactive.py:tiny_cpu,data_dir=/nonexistent")
  mix = [{"name": "aux", "path": aux_dataset, "weight": 1.0}]
  overrides = {"model.aux_targets": "distance+pose", "input.mixture": mix, "train.steps": 6,
               "train.eval_every": 6, "train.ckpt_every": 6, "input.val_fraction": 0.0,
               "evals": {"all": {"mixture": mix, "split": "all", "batch_size": 4}}}
  cfg = configs.apply_overrides(cfg, [f"{k}={json.dumps(v)}" for k, v in overrides.items()])
  res = loop.train(cfg, str(tmp_path / "run"), tasks.get_task("reactive"), progress=False)
  rows = metrics.read_metrics(str(tmp_path / "run"))
  train_rows = [r for r in rows if "train/aux_distance_mse" in r]
  assert train_rows and np.isfinite(train_rows[-1]["train/aux_pose_mse"])
  assert any("eval/all/accuracy" in r for r in rows)
  from broncho_jax.models import policy_step
  from flax import nnx
  model = nnx.merge(res["graphdef"], res["state"].params, res["state"].model_state)
  params = policy_step.stream_params(model)
  obs = jnp.zeros((1, 2) + FRAME_HW + (3,), jnp.uint8)
  assert policy_step.full_forward_logits(params, obs, obs[:, 0]).shape == (1, 7)
  assert hasattr(model, "aux_head") and not hasattr(params.model, "aux_head")   # the step drops the heads
  model.eval()
  np.testing.assert_allclose(np.asarray(policy_step.full_forward_logits(params, obs, obs[:, 0])),
                             np.asarray(model(obs, obs[:, 0])), rtol=1e-4, atol=1e-4)
