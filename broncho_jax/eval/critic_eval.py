"""Critic accuracy in the simulator: does the world-model critic's pick move the scope acceptably?

On held-out (observation history, subgoal) pairs of the offline benchmark (`benchmark_phantom_heldout`:
a phantom tree and seeds training never saw), where the expert oracle labels the right move and the 1-4
acceptable ones, the critic ranks six candidates -- each motion action (forward, backward, left, right, up,
down) held for `steps` steps (the DiT's horizon, 5 for `small`) -- against the subgoal's virtual view.
Why constant sequences: a pair has one labelled next move, and holding it for the rollout is the candidate
that isolates that move; the mixed plans the consensus compares have no per-pair label to score against.

Reported, with n:
  accuracy         -- fraction of pairs where the critic's best candidate's action is acceptable;
  random_baseline  -- the expected accuracy of a uniform random pick among the six: mean(#acceptable motions / 6);
  oracle_agreement -- fraction where the pick equals the oracle's label (random: mean(label is a motion) / 6);
  always_forward   -- accuracy of always picking forward (the phantom's most frequent acceptable move): a
                      critic that beats random but not this has learned the prior, not the view;
  pick_counts      -- how often each action was picked (a degenerate critic picks one action);
  *_no_forward     -- accuracy and random baseline on the pairs where forward is NOT acceptable (where the
                      prior fails and only the view can tell), with their count;
  paired t-test of per-pair acceptability of the pick vs the random pick's expectation.
"""
from __future__ import annotations

import json
import time
from typing import Any, Callable

import numpy as np

from broncho_jax.actions import MOTION_ACTIONS, Action
from broncho_jax.eval import stats

MOTIONS = np.asarray([int(a) for a in MOTION_ACTIONS], np.int32)


def motion_candidates(steps: int) -> np.ndarray:
  """(6, steps) int32: each motion action repeated `steps` times, in the action enum's order."""
  if steps < 1:
    raise ValueError(f"steps must be >= 1, got {steps}")
  return np.repeat(MOTIONS[:, None], int(steps), axis=1)


def critic_accuracy(critic: Callable, data_path: str, n: int = 200, seed: int = 0, *, steps: int | None = None,
                    history: int = 1, split: str = "all", progress: Callable[[int, int], None] | None = None
                    ) -> dict[str, Any]:
  """Accuracy of `critic(history_frames, candidates, target_view) -> (scores, best)` on n pairs of `data_path`.

  Pairs are drawn without replacement (seeded) from the StepSource of `data_path` (history `history`: the
  runtime's P+1 frames; the critic uses the last ones it needs). `steps` defaults to the critic's own horizon
  (`critic.steps`), else 5 (the consensus' plan length).
  """
  from data_pipeline.sources import StepSource
  if n < 2:
    raise ValueError(f"n must be >= 2 (a paired comparison needs two pairs), got {n}")
  steps = int(steps or getattr(critic, "steps", 5))
  src = StepSource(data_path, split=split, history=history)
  if len(src) == 0:
    raise ValueError(f"{data_path}: split {split!r} holds no steps")
  rng = np.random.default_rng(seed)
  idx = np.sort(rng.choice(len(src), size=min(n, len(src)), replace=False))
  candidates = motion_candidates(steps)
  picks, labels, acceptable, seconds = [], [], [], []
  for j, i in enumerate(idx):
    item = src[int(i)]
    t0 = time.perf_counter()
    scores, best = critic(item["obs"], candidates, item["goal"])
    seconds.append(time.perf_counter() - t0)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if scores.shape != (len(candidates),) or not np.all(np.isfinite(scores)) or not 0 <= int(best) < len(scores):
      raise ValueError(f"pair {int(i)}: critic returned scores {scores.tolist()} and best {best}")
    picks.append(int(candidates[int(best), 0]))
    labels.append(int(item["action"]))
    acceptable.append(np.asarray(item["acceptable"], bool))
    if progress is not None:
      progress(j + 1, len(idx))
  picks, labels, acceptable = np.asarray(picks), np.asarray(labels), np.stack(acceptable)
  n_pairs = len(picks)
  hit = acceptable[np.arange(n_pairs), picks].astype(np.float64)
  random_hit = acceptable[:, MOTIONS].sum(axis=1) / len(MOTIONS)
  label_motion = np.isin(labels, MOTIONS)
  test = stats.paired_t_test(hit, random_hit)
  no_fwd = ~acceptable[:, int(Action.FORWARD)]
  return {
      "n": int(n_pairs), "data_path": data_path, "split": split, "seed": int(seed), "steps": steps,
      "candidates": "each of the 6 motion actions held for `steps` steps",
      "accuracy": float(hit.mean()), "accuracy_se": float(hit.std(ddof=1) / np.sqrt(n_pairs)),
      "random_baseline": float(random_hit.mean()),
      "oracle_agreement": float(np.mean(picks == labels)),
      "oracle_agreement_random": float(label_motion.mean() / len(MOTIONS)),
      "always_forward": float(acceptable[:, int(Action.FORWARD)].mean()),
      "pick_counts": {Action(int(a)).name.lower(): int(np.sum(picks == a)) for a in MOTIONS},
      "label_counts": {Action(int(a)).name.lower(): int(np.sum(labels == a)) for a in range(len(Action))},
      "n_no_forward": int(no_fwd.sum()),
      "accuracy_no_forward": float(hit[no_fwd].mean()) if no_fwd.any() else None,
      "random_baseline_no_forward": float(random_hit[no_fwd].mean()) if no_fwd.any() else None,
      "vs_random_t": _finite(test.t), "vs_random_p": _finite(test.p),
      "decision_s_mean": float(np.mean(seconds[1:] if len(seconds) > 1 else seconds)),
  }


def _finite(x: float) -> float | None:
  return float(x) if np.isfinite(x) else None


def format_report(result: dict[str, Any]) -> str:
  lines = [f"critic accuracy on {result['n']} held-out pairs ({result['data_path']}):",
           f"  acceptable pick  {result['accuracy']:.3f} +- {result['accuracy_se']:.3f}"
           f"   random {result['random_baseline']:.3f}   always-forward {result['always_forward']:.3f}",
           f"  = oracle label   {result['oracle_agreement']:.3f}   random {result['oracle_agreement_random']:.3f}",
           f"  where forward is not acceptable (n={result['n_no_forward']}): {result['accuracy_no_forward']}"
           f"   random {result['random_baseline_no_forward']}",
           f"  picks {result['pick_counts']}   paired t vs random: t={result['vs_random_t']} p={result['vs_random_p']}"]
  return "\n".join(lines) + "\n" + json.dumps(result)
