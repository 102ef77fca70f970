"""`broncho eval --config experiments/critic_quality.py:VARIANT,... --workdir W`: how good the world-model
critic is, in one command -> W/critic_quality.json and W/critic_quality_grid.png.

  rollout        -- per-horizon and per-action PSNR / SSIM / LPIPS of the model's rollouts in the held-out
                    phantom beside copy_last and shift_last (eval/rollout_quality.py);
  decisions      -- accuracy on the decision set (eval/decision_set.py: forward vs another motion, one
                    acceptable; always-forward and a coin score 0.5 by construction) of the critic as
                    deployed (DDIM, `decisions.ddim_steps`), always-forward, random, and, with a reactive
                    run or bundle, the reactive agent's preference between the two candidates; with
                    `decisions.ceilings`, the critic's rule on the candidates' true rendered futures
                    (`true_future`: the ceiling of any world model under that rule) and on shift_last, with
                    other rules and horizons under `ceilings` (eval/decision_ceiling.py);
  ddim_agreement -- over the first `agreement.n` decisions, the fraction where DDIM with k steps picks what
                    the paper's DDPM chain (all T steps, same key) picks, per k; `default` is the smallest k
                    reaching `agreement.threshold` (else the best k, with meets_threshold false);
                    `agreement.n=0` skips it.
Candidates hold their action for the rollout horizon (the critic's plan length), as in eval/critic_eval.py.
Without trained runs the critic is a fresh init of the variant (`weights: random init`): the pipeline runs,
the figures mean nothing, and the JSON says so.
"""
from __future__ import annotations

import functools
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from broncho_jax.agents.critic import Critic, CriticParams, critic_key, rank_candidates
from broncho_jax.eval import decision_ceiling as dc, decision_set as ds_lib, rollout_quality as rq
from broncho_jax.models import diffusion, dit as dit_lib

RESULT_FILE, GRID_FILE = "critic_quality.json", "critic_quality_grid.png"


@functools.partial(jax.jit, static_argnames=("sampler", "ddim_steps"))
def predict_frames(params: CriticParams, first_BxHxWx3: jax.Array, actions_BxK: jax.Array, key: jax.Array, *,
                   sampler: str = "ddim", ddim_steps: int = 4) -> jax.Array:
  """(B, K, H, W, 3) float frames the world model predicts from one uint8 frame per window and K actions.

  A single frame is all a window gives: the context is padded with it, as the runtime pads a short history."""
  vae = nnx.merge(params.vae_graphdef, params.vae)
  z = vae.encode(first_BxHxWx3.astype(jnp.float32) / 255.0)
  ctx = jnp.repeat(z[:, None], params.context_frames, axis=1)
  kwargs = {"steps": ddim_steps} if sampler == "ddim" else {}
  window = diffusion.sample(dit_lib.make_model_fn(params.dit_graphdef, params.dit), ctx, actions_BxK, key,
                            diffusion.Schedule(**params.schedule), n_future=actions_BxK.shape[1], sampler=sampler,
                            **kwargs)
  fut = window[:, params.context_frames:]
  b, k = fut.shape[:2]
  return vae.decode(fut.reshape((b * k,) + fut.shape[2:])).reshape((b, k) + first_BxHxWx3.shape[1:])


def model_predictions(critic: Critic, frames_u8: np.ndarray, actions: np.ndarray, horizon: int, *,
                      sampler: str, ddim_steps: int, batch_size: int) -> np.ndarray:
  """Predictions of every window in fixed-size batches (one compile), the critic's noise key for all."""
  out = []
  for s in range(0, len(frames_u8), batch_size):
    f, a = frames_u8[s:s + batch_size, 0], actions[s:s + batch_size]
    pad = batch_size - len(f)
    if pad:
      f, a = np.concatenate([f, np.repeat(f[-1:], pad, 0)]), np.concatenate([a, np.repeat(a[-1:], pad, 0)])
    acts = jnp.asarray(np.repeat(a[:, None], horizon, axis=1), jnp.int32)
    out.append(np.asarray(predict_frames(critic.params, jnp.asarray(f), acts, critic.key, sampler=sampler,
                                         ddim_steps=ddim_steps))[:batch_size - pad])
  return np.concatenate(out)


def rollout_section(critic: Critic, flown, cfg, workdir: str) -> dict:
  horizon = min(int(cfg.horizon), critic.steps)
  frames, actions = rq.action_windows(flown, int(cfg.n_states), horizon, seed=int(cfg.seed))
  truth = frames[:, 1:].astype(np.float32) / 255.0
  preds = rq.baseline_predictions(frames, actions, horizon)
  preds["model"] = model_predictions(critic, frames, actions, horizon, sampler=str(cfg.sampler),
                                     ddim_steps=int(cfg.ddim_steps), batch_size=int(cfg.batch_size))
  out = {name: rq.summarize(rq.frame_scores(critic.params.lpips, p, truth), actions) for name, p in preds.items()}
  rq.picture_grid(frames, preds, actions, os.path.join(workdir, GRID_FILE))
  out.update({"n_windows": int(len(actions)), "horizon": horizon, "sampler": str(cfg.sampler),
              "ddim_steps": int(cfg.ddim_steps), "grid": GRID_FILE,
              "rows_of_grid": "per action: true frames 0..K / model (frame 0, then k=1..K) / shift_last"})
  return out


@functools.partial(jax.jit, static_argnames=("sampler", "ddim_steps", "clip_x0"))
def _batched_best(params: CriticParams, hist_NxPxHxWx3, cands_NxCxS, goal_NxHxWx3, key, *, sampler: str,
                  ddim_steps: int, clip_x0: float | None) -> jax.Array:
  # The deployed decision (agents/critic.py) vmapped over decisions: the same function, wider matmuls. On this
  # CPU a lone decision of 2 candidates keeps the DiT's matmuls too small to use the cores; the DDPM chain
  # (T denoising steps per decision) is where that matters.
  one = lambda h, c, g: rank_candidates(params, h, c, g, key, ddim_steps=ddim_steps, sampler=sampler,  # noqa: E731
                                        clip_x0=clip_x0)[1]
  return jax.vmap(one)(hist_NxPxHxWx3, cands_NxCxS, goal_NxHxWx3)


def critic_picks(critic: Critic, ds: ds_lib.DecisionSet, horizon: int, limit: int | None = None, *,
                 sampler: str | None = None, ddim_steps: int | None = None, batch: int = 8,
                 plan: str = "held", key: jax.Array | None = None) -> np.ndarray:
  """Column (0/1) of the critic's pick per decision; candidates are `horizon`-step plans of their first action
  (decision_ceiling.candidate_plans: held, or then forward). `sampler` / `ddim_steps` / `key` default to the
  critic's own; decisions go `batch` at a time (the last padded)."""
  n = len(ds) if limit is None else min(int(limit), len(ds))
  batch = min(batch, n)   # a padded row costs as much as a real one (the DDPM chain: T model calls)
  hist = ds.history[:n, -critic.context_frames:]
  cands = dc.candidate_plans(ds.candidates[:n], horizon, plan)
  goal = ds.goal[:n]
  picks = []
  for s in range(0, n, batch):
    h, c, g = hist[s:s + batch], cands[s:s + batch], goal[s:s + batch]
    pad = batch - len(h)
    if pad:
      h, c, g = (np.concatenate([x, np.repeat(x[-1:], pad, 0)]) for x in (h, c, g))
    best = _batched_best(critic.params, jnp.asarray(h), jnp.asarray(c), jnp.asarray(g),
                         critic.key if key is None else key,
                         sampler=sampler or critic.sampler, ddim_steps=int(ddim_steps or critic.ddim_steps),
                         clip_x0=critic.clip_x0)
    picks.append(np.asarray(best)[:batch - pad])
  return np.concatenate(picks).astype(np.int32)


def reactive_picks(source: str, ds: ds_lib.DecisionSet, batch: int = 16) -> np.ndarray:
  """The reactive agent's preference between each decision's two candidates: the higher of their logits."""
  from broncho_jax.eval import policies
  logits_fn, p = policies.window_logits(source)   # decisions are independent windows, not one stream
  hist = ds.history[:, -(p + 1):]
  if hist.shape[1] < p + 1:   # pad with the oldest frame, as the runtime does at episode start
    hist = np.concatenate([np.repeat(hist[:, :1], p + 1 - hist.shape[1], 1), hist], axis=1)
  logits = np.concatenate([np.asarray(logits_fn(hist[s:s + batch], ds.goal[s:s + batch]))
                           for s in range(0, len(ds), batch)])
  return preference_picks(logits, ds.candidates)


def preference_picks(logits_Nx7: np.ndarray, candidates_Nx2: np.ndarray) -> np.ndarray:
  """Column of the candidate whose first action has the higher logit (the agent's top-1 among the two)."""
  return np.argmax(np.take_along_axis(np.asarray(logits_Nx7), candidates_Nx2, axis=1), axis=1).astype(np.int32)


def agreement_section(critic: Critic, ds: ds_lib.DecisionSet, horizon: int, cfg, plan: str = "held") -> dict:
  n = min(int(cfg.n), len(ds))
  t0 = time.perf_counter()
  ddpm = critic_picks(critic, ds, horizon, n, sampler="ddpm", plan=plan)
  out: dict[str, Any] = {"n": n, "ddpm_seconds_per_decision": (time.perf_counter() - t0) / max(n, 1),
                         "ddpm_accuracy": float(np.mean(ddpm == ds.good[:n])), "ddpm_picks": ddpm.tolist()}
  if cfg.get("ddpm_reseed", False):
    # DDPM is stochastic: the same chain under another noise key says how often its own pick flips, the
    # ceiling of any sampler's agreement with one DDPM draw (it costs a second chain).
    again = critic_picks(critic, ds, horizon, n, sampler="ddpm", plan=plan, key=critic_key(critic.seed + 1))
    out["ddpm_reseeded"] = float(np.mean(again == ddpm))
  for k in cfg.ddim_steps:
    picks = critic_picks(critic, ds, horizon, n, sampler="ddim", ddim_steps=int(k), plan=plan)
    out[str(int(k))] = float(np.mean(picks == ddpm))
  ks = [int(k) for k in cfg.ddim_steps]
  passing = [k for k in ks if out[str(k)] >= float(cfg.threshold)]
  out["default"] = min(passing) if passing else max(ks, key=lambda k: (out[str(k)], -k))
  out["meets_threshold"], out["threshold"] = bool(passing), float(cfg.threshold)
  return out


def load_critic(config) -> Critic:
  from broncho_jax.export import critic as critic_export
  c = config.critic
  if c.dit_workdir:
    return critic_export.load_critic(c.vae_workdir or None, c.dit_workdir, ddim_steps=int(config.decisions.ddim_steps))
  return critic_export.random_critic(str(config.variant), ddim_steps=int(config.decisions.ddim_steps))


def fly(config) -> ds_lib.HeldoutFlights:
  w = config.world
  return ds_lib.fly_heldout(seed=int(w.seed), tree_seed=int(w.tree_seed), targets=tuple(w.targets) or None,
                            epsilon=float(w.epsilon), max_steps=int(w.max_steps))


def run(config, workdir: str, flown: ds_lib.HeldoutFlights | None = None) -> dict:
  """Every section of critic_quality.json (module docstring); returns the written dict. `flown`: flights of
  `fly(config)` made earlier (tests share them)."""
  os.makedirs(workdir, exist_ok=True)
  t0 = time.time()
  critic = load_critic(config)
  flown = flown or fly(config)
  result: dict[str, Any] = {"weights": critic.source.get("weights", "trained"), "variant": str(config.variant),
                            "world": flown.source}
  path = os.path.join(workdir, RESULT_FILE)

  def write():   # after every section: on a loaded CPU the DDPM chain is long, the sections before it are kept
    with open(path, "w") as f:
      json.dump(dict(result, seconds=round(time.time() - t0, 1)), f, indent=2)

  result["rollout"] = rollout_section(critic, flown, config.rollout, workdir)
  write()
  horizon = result["rollout"]["horizon"]
  p = 0
  if config.reactive:
    from broncho_jax.eval import policies
    p = int(policies.policy_logits(config.reactive)[1])
  ds = ds_lib.draw_decisions(flown, int(config.decisions.n), seed=int(config.decisions.seed),
                             history=max(p, critic.context_frames - 1))
  plan = str(config.decisions.get("plan", "held"))
  picks = critic_picks(critic, ds, horizon, plan=plan)
  dec: dict[str, Any] = {"n": len(ds), "critic": ds_lib.accuracy(ds, picks)["accuracy"],
                         "always_forward": ds_lib.accuracy(ds, ds_lib.always_forward_picks(ds))["accuracy"],
                         "random": 0.5, "reactive_top1": None, "critic_detail": ds_lib.accuracy(ds, picks),
                         "critic_ddim_steps": critic.ddim_steps, "plan": plan,
                         "categories": ds_lib.category_counts(ds),
                         "random_note": "expected accuracy of a coin: every decision has one acceptable candidate "
                                        "of two"}
  if config.reactive:
    rp = reactive_picks(config.reactive, ds)
    dec["reactive_top1"] = ds_lib.accuracy(ds, rp)["accuracy"]
    dec["reactive_detail"] = ds_lib.accuracy(ds, rp)
  if config.decisions.get("ceilings", True):
    # The critic's rule on futures no world model has to guess (eval/decision_ceiling.py): what accuracy any
    # model could reach under LPIPS-to-subgoal ranking, and what the geometric baseline reaches.
    ceil = dc.ceiling_section(critic, flown.env, ds, horizon, int(config.decisions.seed), plan=plan,
                              plans=tuple(config.decisions.get("ceiling_plans", dc.PLANS)))
    dec.update(true_future=ceil.pop("true_future"), shift_last=ceil.pop("shift_last"), ceilings=ceil)
  result["decisions"] = dec
  write()
  if int(config.agreement.n) > 0:   # 0 skips the DDPM chain (T model calls per decision), the slow part
    result["ddim_agreement"] = agreement_section(critic, ds, horizon, config.agreement, plan=plan)
  result["seconds"] = round(time.time() - t0, 1)
  write()
  return result
