"""The world model's `vae` and `dit` tasks run end to end through the shared trainer on a tiny synthetic dataset.

The dataset is built with the real `StepDatasetBuilder`: frames are smooth random blobs, so the VAE has
something to reconstruct; executed actions differ from the expert label on every third step, so windows
that read the label instead of the executed action would be caught.
"""
import json
import os

import jax
import numpy as np
import pytest

from broncho_jax import configs
from broncho_jax.formats.episode import make_episode
from broncho_jax.actions import Action, NUM_ACTIONS
from broncho_jax.train import loop, metrics, tasks
from broncho_jax.train.tasks import world_model as wm_task
from data_pipeline import builders, sources, tfds_io, world_model_input as wmi
from broncho_jax.constants import FRAME_HW

H, W = FRAME_HW


class WorldModelTestData(tfds_io.StepDatasetBuilder):
  """Synthetic step dataset for the world-model task tests."""


def _episode(ep: int, length: int, rng: np.random.Generator) -> dict:
  yy, xx = np.mgrid[:H, :W]
  img = np.zeros((length, H, W, 3), np.uint8)
  cy, cx = rng.uniform(10, 54), rng.uniform(10, 75)
  for i in range(length):
    blob = np.exp(-((yy - cy - i) ** 2 + (xx - cx - 2 * i) ** 2) / 120.0)
    img[i] = (np.stack([blob, 0.5 * blob, 1 - blob], -1) * 220 + 10).astype(np.uint8)
  action = rng.integers(0, NUM_ACTIONS, length)
  acceptable = np.zeros((length, NUM_ACTIONS), bool)
  acceptable[np.arange(length), action] = True
  executed = np.where(np.arange(length) % 3 == 2, (action + 1) % NUM_ACTIONS, action)
  return make_episode(img, img[::-1].copy(), action, executed_action=executed, acceptable=acceptable,
                      trajectory_id=f"traj{ep}")


@pytest.fixture(scope="module")
def data_path(tmp_path_factory):
  rng = np.random.default_rng(0)
  episodes = [_episode(e, 6 + e % 3, rng) for e in range(8)]
  cfg = tfds_io.StepBuilderConfig(name="wm", episodes_fn=lambda: iter(episodes))
  return tfds_io.build_step_dataset(WorldModelTestData, cfg, str(tmp_path_factory.mktemp("wm_data"))).data_dir


def _mixture(path):
  return json.dumps([{"name": "test", "path": path, "weight": 1.0}])


@pytest.fixture(scope="module")
def vae_run(data_path, tmp_path_factory):
  cfg = configs.load_config("experiments/vae.py:tiny")
  configs.apply_overrides(cfg, [f"input.mixture={_mixture(data_path)}", f"evals.val.mixture={_mixture(data_path)}",
                                "input.val_fraction=0.3", "input.read_threads=0"])
  workdir = str(tmp_path_factory.mktemp("vae_run"))
  res = loop.train(cfg, workdir, tasks.get_task("vae"), progress=False)
  return workdir, res


@pytest.fixture(scope="module")
def dit_run(data_path, vae_run, tmp_path_factory):
  cfg = configs.load_config(f"experiments/world_model.py:tiny,vae_workdir={vae_run[0]}")
  configs.apply_overrides(cfg, [f"input.mixture={_mixture(data_path)}", f"evals.val.mixture={_mixture(data_path)}",
                                "input.val_fraction=0.3"])
  workdir = str(tmp_path_factory.mktemp("dit_run"))
  res = loop.train(cfg, workdir, tasks.get_task("dit"), progress=False)
  return workdir, res, cfg


def test_vae_task_trains_and_reports_psnr_ssim(vae_run):
  workdir, res = vae_run
  assert int(res["state"].step) == 2
  rows = metrics.read_metrics(workdir)
  ev = [r for r in rows if "eval/val/psnr" in r][-1]
  # Two steps from init: reported, not yet good (that training improves it: the trained world model below).
  assert ev["eval/val/n"] > 0 and 0.0 < ev["eval/val/psnr"] < 60.0 and -1.0 <= ev["eval/val/ssim"] <= 1.0
  assert len([r for r in rows if "train/loss" in r]) == 2          # log_every 1
  # The running latent statistics moved off their initial values during training (they are model state).
  assert not np.allclose(np.asarray(res["state"].model_state["latent_std"][...]), 1.0)


def test_the_critic_checks_the_dits_vae_by_weights_not_by_path(vae_run, dit_run, tmp_path, caplog):
  import shutil

  from flax import nnx

  from broncho_jax.export import critic as critic_export
  from broncho_jax.train import restore
  copy = str(tmp_path / "vae_copy")
  shutil.copytree(vae_run[0], copy)
  _, _, model = restore.load_run(copy, task="vae")
  assert critic_export.same_vae_weights(vae_run[0], model) is True
  assert critic_export.same_vae_weights(str(tmp_path / "gone"), model) is None
  params = nnx.state(model, nnx.Param)
  leaf = jax.tree.leaves(params)[0]
  nnx.update(model, jax.tree.map(lambda x: x + 1e-3 if x is leaf else x, params))   # one leaf off: another VAE
  assert critic_export.same_vae_weights(vae_run[0], model) is False
  # Through load_params: a copy of the DiT's own VAE is silent (it warned before, by path).
  with caplog.at_level("WARNING", logger=critic_export.logger.name):
    from_copy, source = critic_export.load_params(copy, dit_run[0])
  assert not caplog.records and source["vae_workdir"] == copy
  # The DiT's VAE run moved away: the DiT still loads (its latent shape from the given VAE), with a warning.
  moved = str(tmp_path / "vae_moved")
  os.rename(vae_run[0], moved)
  try:
    with caplog.at_level("WARNING", logger=critic_export.logger.name):
      params, _ = critic_export.load_params(moved, dit_run[0])
  finally:
    os.rename(moved, vae_run[0])
  assert len(caplog.records) == 1 and "no readable run" in caplog.records[0].getMessage()
  assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params.dit), jax.tree.leaves(from_copy.dit)))
  assert params.max_steps == from_copy.max_steps and params.image_shape == from_copy.image_shape


def test_dit_task_trains_on_frozen_latents_and_reports_action_sensitivity(dit_run):
  workdir, res, _ = dit_run
  assert int(res["state"].step) == 2
  ev = [r for r in metrics.read_metrics(workdir) if "eval/val/eps_loss" in r][-1]
  assert ev["eval/val/n"] > 0
  # Near initialisation (adaLN-Zero: eps_pred ~ 0) the loss is close to E[eps^2] = 1, whatever the actions; that
  # a trained model reads its actions is test_a_trained_world_model_scores_shuffled_actions_worse.
  assert 0.5 < ev["eval/val/eps_loss"] < 1.5 and 0.5 < ev["eval/val/eps_loss_shuffled_actions"] < 1.5


def test_latent_windows_match_encoding_the_window_source(data_path, vae_run):
  """The precomputed-latent windows hold exactly the frames and executed actions of `WindowSource`."""
  workdir = vae_run[0]
  lw = wm_task.latent_windows(workdir, data_path, "train", 0, 2, 0.3, "", True, 8)
  ws = sources.WindowSource(data_path, split="train", context=0, horizon=2, val_fraction=0.3)
  assert len(lw) == len(ws) > 0
  encode, _ = wm_task._vae_fns(workdir)
  for i in (0, len(ws) // 2, len(ws) - 1):
    item = ws[i]
    frames = np.concatenate([item["context"], item["future"]])
    np.testing.assert_allclose(lw[i]["latents"], np.asarray(encode(frames)), atol=1e-5)
    np.testing.assert_array_equal(lw[i]["actions"], item["actions"])
    np.testing.assert_allclose(lw[i]["latents_mirrored"], np.asarray(encode(frames[:, :, ::-1])), atol=1e-5)


def test_mirror_draw_takes_mirrored_latents_and_swaps_left_right():
  lat, mir = np.zeros((3, 2, 2, 1), np.float32), np.ones((3, 2, 2, 1), np.float32)
  ex = {"latents": lat, "latents_mirrored": mir, "episode_id": 0, "step_index": 0,
        "actions": np.asarray([Action.LEFT, Action.RIGHT, Action.UP], np.int32)}
  out = wmi.MirrorDraw(1.0, 0, 10).map_with_index(0, ex)
  np.testing.assert_array_equal(out["latents"], mir)
  np.testing.assert_array_equal(out["actions"], [Action.RIGHT, Action.LEFT, Action.UP])
  kept = wmi.MirrorDraw(0.0, 0, 10).map_with_index(0, ex)
  np.testing.assert_array_equal(kept["latents"], lat)
  assert "latents_mirrored" not in kept


def test_evaluate_world_model_reports_per_step_metrics_and_baseline(data_path, vae_run, dit_run):
  from broncho_jax.eval.world_model_eval import evaluate_world_model
  res = evaluate_world_model(vae_run[0], dit_run[0], data_path, horizon=2, ddim_steps=2, n=3, batch_size=2)
  assert res["n"] >= 1
  for k in ("psnr_model", "ssim_model", "psnr_copy_last", "ssim_copy_last", "psnr_vae", "psnr_shuffled"):
    assert len(res[k]) == 2 and np.isfinite(res[k]).all()
  with pytest.raises(ValueError, match="horizon"):
    evaluate_world_model(vae_run[0], dit_run[0], data_path, horizon=3, ddim_steps=2, n=1)


class TripletTestData(builders.ExplorationTriplets):
  """Synthetic exploration-triplet dataset."""
  name = "wm_triplet_test_data"


def test_exploration_triplets_become_windows_of_consecutive_frames(tmp_path):
  rng = np.random.default_rng(1)
  eps = []
  for e in range(3):
    frames = rng.integers(0, 255, (6, H, W, 3), dtype=np.uint8)   # 5 moves: 6 frames
    acc = np.zeros((5, NUM_ACTIONS), bool)
    acts = rng.integers(0, NUM_ACTIONS, 5)
    acc[np.arange(5), acts] = True
    first, last = np.zeros(5, bool), np.zeros(5, bool)
    first[0], last[-1] = True, True
    eps.append({"pre/image": frames[:-1], "post/image": frames[1:], "pre/pose": np.zeros((5, 7), np.float32),
                "post/pose": np.zeros((5, 7), np.float32), "action": acts, "acceptable": acc,
                "contact": np.zeros(5, bool), "limited": np.zeros(5, bool), "generation": np.zeros(5, np.int64),
                "is_first": first, "is_last": last, "domain": "phantom", "tree_id": "t", "target": "RB1",
                "trajectory_id": f"x{e}", "source": "exploration", "_frames": frames})
  clean = [{k: v for k, v in ep.items() if k != "_frames"} for ep in eps]
  cfg = tfds_io.StepBuilderConfig(name="trip", episodes_fn=lambda: iter(clean))
  path = tfds_io.build_step_dataset(TripletTestData, cfg, str(tmp_path)).data_dir
  got = wmi.load_frames(path, split="all", context=1, horizon=3)
  assert len(got.anchors) == 3 * 2   # 6 frames, windows of 1+1 context and 3 future: anchors at frames 1, 2
  np.testing.assert_array_equal(got.frames[:6], eps[0]["_frames"])
  a = int(got.anchors[1])   # episode 0, anchor frame 2: frames 1..5, actions 2..4
  np.testing.assert_array_equal(got.frames[a - 1:a + 4], eps[0]["_frames"][1:6])
  np.testing.assert_array_equal(got.executed[a:a + 3], eps[0]["action"][2:5])


# ------------------------------------------------------------ a world model that has something to learn
# The blob above drifts the same way whatever the actions; here each executed action moves it (forward grows it,
# backward shrinks it, the bends shift it; left/right are horizontal, so mirroring swaps them as the input does).
MOVES = {0: (0, 0, 1.5), 1: (0, 0, 0.67), 2: (0, -10, 1.0), 3: (0, 10, 1.0), 4: (-8, 0, 1.0), 5: (8, 0, 1.0),
         6: (0, 0, 1.0)}


class ActionWorldTestData(tfds_io.StepDatasetBuilder):
  """Synthetic step dataset whose frames follow the executed actions."""


def _action_episode(ep: int, length: int, rng: np.random.Generator) -> dict:
  yy, xx = np.mgrid[:H, :W]
  cy, cx, sigma = rng.uniform(20, 44), rng.uniform(25, 60), 150.0
  executed = rng.integers(0, NUM_ACTIONS, length)
  img = np.zeros((length, H, W, 3), np.uint8)
  for i in range(length):
    blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / sigma)
    img[i] = (np.stack([blob, 0.5 * blob, 1 - blob], -1) * 220 + 10).astype(np.uint8)
    dy, dx, grow = MOVES[int(executed[i])]
    cy, cx, sigma = np.clip(cy + dy, 8, H - 8), np.clip(cx + dx, 8, W - 8), np.clip(sigma * grow, 50, 500)
  return make_episode(img, img[::-1].copy(), executed, executed_action=executed, trajectory_id=f"traj{ep}")


@pytest.fixture(scope="module")
def trained_world_model(tmp_path_factory):
  """A VAE (100 steps) and a DiT (600 steps) trained on it: about a minute on this 2-core machine."""
  rng = np.random.default_rng(0)
  episodes = [_action_episode(e, 12, rng) for e in range(24)]
  cfg = tfds_io.StepBuilderConfig(name="wm_actions", episodes_fn=lambda: iter(episodes))
  path = tfds_io.build_step_dataset(ActionWorldTestData, cfg, str(tmp_path_factory.mktemp("wm_action_data"))).data_dir
  common = [f"input.mixture={_mixture(path)}", f"evals.val.mixture={_mixture(path)}", "input.val_fraction=0.3",
            "input.batch_size=8", "opt.lr=2e-3"]
  runs = {}
  for task, steps, extra in (("vae", 100, ["input.read_threads=0"]),
                             ("dit", 600, ["opt.warmup_steps=10", "evals.val.batch_size=16",
                                           "evals.val.max_batches=0"])):
    spec = "experiments/vae.py:tiny" if task == "vae" else f"experiments/world_model.py:tiny,vae_workdir={runs['vae']}"
    cfg = configs.load_config(spec)
    configs.apply_overrides(cfg, common + extra + [f"train.steps={steps}", f"train.log_every={steps // 4}",
                                                   f"train.eval_every={steps}", f"train.ckpt_every={steps}"])
    runs[task] = str(tmp_path_factory.mktemp(f"{task}_trained"))
    loop.train(cfg, runs[task], tasks.get_task(task), progress=False)
  return path, runs["vae"], runs["dit"]


def test_a_trained_world_model_scores_shuffled_actions_worse(trained_world_model):
  """Another window's actions make the trained DiT's noise prediction worse (measured +8%, in every timestep
  bucket) and its rollouts further from the true frames (measured 20.0 vs 18.3 dB)."""
  from broncho_jax.eval.world_model_eval import evaluate_world_model
  path, vae, dit = trained_world_model
  vae_ev = [r for r in metrics.read_metrics(vae) if "eval/val/psnr" in r][-1]
  assert vae_ev["eval/val/psnr"] > 20.0                     # measured 27.5 dB: the latents show the blob
  rows = metrics.read_metrics(dit)
  losses = [r["train/loss"] for r in rows if "train/loss" in r]
  assert losses[-1] < 0.5 * losses[0]
  ev = [r for r in rows if "eval/val/eps_loss" in r][-1]
  assert ev["eval/val/n"] >= 32
  assert ev["eval/val/eps_loss_shuffled_actions"] > 1.03 * ev["eval/val/eps_loss"]
  assert ev["eval/val/action_gap"] == pytest.approx(ev["eval/val/eps_loss_shuffled_actions"] - ev["eval/val/eps_loss"])
  res = evaluate_world_model(vae, dit, path, horizon=2, ddim_steps=4, n=16, batch_size=8)
  assert res["psnr_model_mean"] > res["psnr_shuffled_mean"] + 0.5
