"""Ceilings of the critic's rule on the decision set: how well ranking candidates by their distance to the
subgoal view can do when the rollouts are not the world model's guesses.

The critic (agents/critic.py `rank_candidates`) picks the candidate whose predicted frame at the end of its
K-step plan has the lower LPIPS to the subgoal's virtual view. Before a world model is blamed for a
low decision accuracy, the rule itself is measured on futures a world model could at best reproduce:
  true_future          -- each candidate's real future: the decision's pose, the candidate's plan run
                          through the env's kinematics (eval/rollout_quality.held_poses), rendered real-style
                          like the decision set's frames: what a perfect world model gives under this rule;
  true_future_vae      -- the same frames through the critic's VAE (encode, decode): a perfect latent model;
  true_future_virtual  -- the same poses rendered in the subgoal's own virtual style: the rule without the
                          real-vs-virtual appearance gap (a diagnostic; no model predicts this);
  shift_last           -- eval/rollout_quality's geometric baseline (the last frame warped by the motion;
                          models/warp_prior.py's composed homographies, so plans of mixed actions warp too).
Candidates are plans of K actions: the first action held (`held`, the critic's evaluation so far) or taken
once and followed by forward (`then_forward`, `candidate_plans` says why).
Each source is ranked by several rules on the same (N, 2, K) distances, so a rule's cost is separated from the
rollouts' quality: `final_lpips` (the critic's), `lpips_at_k` (the rule with a shorter horizon k), `min_lpips`
(the closest the candidate ever gets), `mean_lpips`, and `final_ssim` (SSIM, higher = closer).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.actions import Action
from broncho_jax.eval import decision_set as ds_lib, rollout_quality as rq
from broncho_jax.metrics import lpips as lpips_lib
from broncho_jax.metrics.ssim import ssim_batch
from broncho_jax.models import warp_prior

SOURCES = ("true_future", "true_future_vae", "true_future_virtual", "shift_last")
# A distinct render seed: the futures' sensor noise must not replay the decision frames' draws.
_RENDER_SALT = 7919
PLANS = ("held", "then_forward")


def candidate_plans(candidates_Nx2: np.ndarray, horizon: int, plan: str = "held") -> np.ndarray:
  """(N, 2, K) int32 action sequences of each decision's two candidates: the first action held K steps (the
  critic's evaluation so far), or taken once and followed by forward ("then_forward": a bend that aligns the
  tip with the lumen and then advances, as the scope is flown; a bend held 5 steps turns 45 deg)."""
  c = np.asarray(candidates_Nx2, np.int32)[..., None]
  if plan == "held":
    return np.repeat(c, horizon, axis=2)
  if plan == "then_forward":
    return np.concatenate([c, np.full(c.shape[:2] + (horizon - 1,), int(Action.FORWARD), np.int32)], axis=2)
  raise ValueError(f"unknown plan {plan!r}; use one of {PLANS}")


def candidate_poses(env, ds: ds_lib.DecisionSet, plans_Nx2xK: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(positions (N, 2, K, 3), rotations (N, 2, K, 3, 3)) after steps 1..K of each candidate's plan."""
  if ds.position is None:
    raise ValueError("the decision set carries no poses (draw it with decision_set.draw_decisions)")
  n, _, k = plans_Nx2xK.shape
  pos = np.repeat(ds.position, 2, 0)
  rot = np.repeat(ds.rotation, 2, 0)
  p, r = rq.held_poses(env, pos, rot, plans_Nx2xK.reshape(2 * n, k), k)
  return p[:, 1:].reshape(n, 2, k, 3), r[:, 1:].reshape(n, 2, k, 3, 3)


def true_futures(env, ds: ds_lib.DecisionSet, plans_Nx2xK: np.ndarray, seed: int, style: str = "real"
                 ) -> np.ndarray:
  """(N, 2, K, H, W, 3) uint8 frames of each candidate's real future."""
  p, r = candidate_poses(env, ds, plans_Nx2xK)
  frames = ds_lib.render_poses(env, p.reshape(-1, 3), r.reshape(-1, 3, 3), int(seed) + _RENDER_SALT, style=style)
  return frames.reshape(p.shape[:3] + frames.shape[1:])


def shift_futures(ds: ds_lib.DecisionSet, plans_Nx2xK: np.ndarray) -> np.ndarray:
  """(N, 2, K, H, W, 3) float [0, 1]: the last history frame warped by each candidate's plan (the composed
  homographies of models/warp_prior.py at stride 1: rollout_quality's shift_last for a held action)."""
  n, _, k = plans_Nx2xK.shape
  last = jnp.asarray(np.repeat(ds.history[:, -1], 2, 0), jnp.float32) / 255.0
  out = np.asarray(warp_prior.warp_latents(last, jnp.asarray(plans_Nx2xK.reshape(2 * n, k)), 1.0))
  return out.reshape((n, 2) + out.shape[1:])


@jax.jit
def _vae_roundtrip(critic_params, x_BxHxWx3):
  vae = nnx.merge(critic_params.vae_graphdef, critic_params.vae)
  return vae.decode(vae.encode(x_BxHxWx3))


def vae_roundtrip(critic_params, frames: np.ndarray, batch: int = 64) -> np.ndarray:
  """Frames (..., H, W, 3) float [0, 1] through the critic's VAE (posterior mean, as the critic encodes)."""
  flat = np.asarray(frames, np.float32).reshape((-1,) + frames.shape[-3:])
  out = []
  for s in range(0, len(flat), batch):   # fixed batch (padded), one compile
    x = flat[s:s + batch]
    pad = batch - len(x)
    x = np.concatenate([x, np.repeat(x[-1:], pad, 0)]) if pad else x
    out.append(np.asarray(_vae_roundtrip(critic_params, jnp.asarray(x)))[:batch - pad])
  return np.clip(np.concatenate(out), 0.0, 1.0).reshape(frames.shape)


def goal_distances(lpips_params, futures_NxCxKxHxWx3: np.ndarray, goal_NxHxWx3: np.ndarray, batch: int = 128
                   ) -> dict[str, np.ndarray]:
  """{"lpips", "ssim"} (N, C, K) of every future frame against its decision's goal (inputs float [0, 1])."""
  f = np.asarray(futures_NxCxKxHxWx3, np.float32)
  n, c, k = f.shape[:3]
  flat = f.reshape((-1,) + f.shape[3:])
  goal = np.repeat(np.asarray(goal_NxHxWx3, np.float32), c * k, axis=0)
  lp, ss = [], []
  for s in range(0, len(flat), batch):
    x, y = jnp.asarray(flat[s:s + batch]), jnp.asarray(goal[s:s + batch])
    lp.append(np.asarray(lpips_lib.lpips_distance(lpips_params, x, y)))
    ss.append(np.asarray(ssim_batch(x, y)))
  return {"lpips": np.concatenate(lp).reshape(n, c, k), "ssim": np.concatenate(ss).reshape(n, c, k)}


def rule_picks(dist: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Column picked per decision by each ranking rule (module docstring) of (N, 2, K) distances. Ties go to
  column 0 (argmin's), which the decision set's shuffled order turns into a coin."""
  lp, ss = dist["lpips"], dist["ssim"]
  out = {"final_lpips": np.argmin(lp[:, :, -1], 1), "min_lpips": np.argmin(lp.min(2), 1),
         "mean_lpips": np.argmin(lp.mean(2), 1), "final_ssim": np.argmax(ss[:, :, -1], 1)}
  for j in range(lp.shape[2]):
    out[f"lpips_at_{j + 1}"] = np.argmin(lp[:, :, j], 1)
  return {k: v.astype(np.int32) for k, v in out.items()}


def ceiling_section(critic, env, ds: ds_lib.DecisionSet, horizon: int, seed: int, *, plan: str = "held",
                    plans=PLANS, sources=SOURCES) -> dict:
  """{"rules": {plan: {source: {rule: accuracy detail (decision_set.accuracy)}}}} and the headline
  `true_future` / `shift_last` accuracies of the critic's own rule (final_lpips) under its `plan`."""
  goal = ds.goal.astype(np.float32) / 255.0
  out: dict = {"horizon": int(horizon), "plan": plan, "rules": {}}
  for pl in dict.fromkeys((plan,) + tuple(plans)):
    plans_Nx2xK = candidate_plans(ds.candidates, horizon, pl)
    real, res = None, {}
    for name in sources:
      if name == "shift_last":
        fut = shift_futures(ds, plans_Nx2xK)
      elif name == "true_future_virtual":
        fut = true_futures(env, ds, plans_Nx2xK, seed, style="virtual").astype(np.float32) / 255.0
      else:
        if real is None:
          real = true_futures(env, ds, plans_Nx2xK, seed).astype(np.float32) / 255.0
        fut = vae_roundtrip(critic.params, real) if name == "true_future_vae" else real
      dist = goal_distances(critic.params.lpips, fut, goal)
      res[name] = {rule: ds_lib.accuracy(ds, p) for rule, p in rule_picks(dist).items()}
      # How far apart the two candidates' scores are under the critic's rule, beside how far the goal is: a
      # rule whose candidates differ by far less than their distance to the goal decides on small margins.
      res[name]["final_lpips_gap"] = float(np.abs(dist["lpips"][:, 0, -1] - dist["lpips"][:, 1, -1]).mean())
      res[name]["final_lpips_mean"] = float(dist["lpips"][:, :, -1].mean())
    out["rules"][pl] = res
  for name in ("true_future", "shift_last"):
    if name in out["rules"][plan]:
      out[name] = out["rules"][plan][name]["final_lpips"]["accuracy"]
  return out
