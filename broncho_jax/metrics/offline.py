"""Offline benchmark metrics (the paper's protocol): a prediction is correct if it is in the acceptable set.

Each (real, virtual) pair carries 1-4 acceptable actions. Treating the predicted action as a one-element
label set and the acceptable actions as the true set gives multi-label precision, recall and F1:
- `samples` average: per pair, precision = 1 if correct else 0, recall = correct / |acceptable|;
- `macro`: per action class (TP: predicted c and c acceptable; FP: predicted c, not acceptable;
  FN: c acceptable, not predicted), then averaged over classes that occur;
- `micro`: the same counts pooled over classes.
Also `accuracy` (= samples precision) and per-domain breakdowns. Checked against scikit-learn in the tests.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from broncho_jax.actions import NUM_ACTIONS, Action


def _indicator(pred: np.ndarray) -> np.ndarray:
  out = np.zeros((len(pred), NUM_ACTIONS), bool)
  out[np.arange(len(pred)), pred] = True
  return out


def _safe_div(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return np.divide(a, b, out=np.zeros_like(a), where=b > 0)


def _f1(p, r):
  return _safe_div(2 * p * r, p + r)


def multilabel_prf(pred: Sequence[int], acceptable: np.ndarray) -> dict[str, float]:
  """Precision/recall/F1 (samples, macro, micro) and accuracy of predicted actions vs acceptable sets."""
  pred = np.asarray(pred, np.int64)
  acc = np.asarray(acceptable, bool)
  if acc.ndim != 2 or acc.shape != (len(pred), NUM_ACTIONS):
    raise ValueError(f"acceptable must be (N, {NUM_ACTIONS}) for N={len(pred)} predictions, got {acc.shape}")
  if len(pred) == 0:
    raise ValueError("no predictions to score")
  p_ind = _indicator(pred)
  tp = (p_ind & acc).sum(0)
  fp = (p_ind & ~acc).sum(0)
  fn = (~p_ind & acc).sum(0)
  correct = (p_ind & acc).any(1)
  s_prec = correct.astype(np.float64)
  s_rec = _safe_div(correct, acc.sum(1))
  present = (tp + fp + fn) > 0   # scikit-learn's macro averages over all labels; we mirror it with zero_division=0
  c_prec, c_rec = _safe_div(tp, tp + fp), _safe_div(tp, tp + fn)
  out = {
      "accuracy": float(correct.mean()),
      "precision_samples": float(s_prec.mean()), "recall_samples": float(s_rec.mean()),
      "f1_samples": float(_f1(s_prec, s_rec).mean()),
      "precision_macro": float(c_prec.mean()), "recall_macro": float(c_rec.mean()),
      "f1_macro": float(_f1(c_prec, c_rec).mean()),
      "precision_micro": float(_safe_div(tp.sum(), tp.sum() + fp.sum())),
      "recall_micro": float(_safe_div(tp.sum(), tp.sum() + fn.sum())),
      "classes_present": int(present.sum()), "n": int(len(pred)),
  }
  out["f1_micro"] = float(_f1(out["precision_micro"], out["recall_micro"]))
  return out


def chance_accuracy(acceptable: np.ndarray) -> float:
  """Expected accuracy of a uniformly random action: mean |acceptable| / 7."""
  return float(np.asarray(acceptable, bool).sum(1).mean() / NUM_ACTIONS)


def by_domain(pred, acceptable, domains) -> dict[str, dict[str, float]]:
  domains = np.asarray(domains)
  return {str(d): multilabel_prf(np.asarray(pred)[domains == d], np.asarray(acceptable)[domains == d])
          for d in np.unique(domains)}


def switch_scores(pred, acceptable) -> dict[str, float]:
  """The switch class alone (precision, recall among pairs where switch is acceptable, and counts): the label
  closed-loop success hinges on, a few percent of the pairs, so the pooled scores hide it."""
  pred, acc = np.asarray(pred, np.int64), np.asarray(acceptable, bool)
  s = int(Action.SWITCH)
  predicted, allowed = pred == s, acc[:, s]
  tp = int((predicted & allowed).sum())
  return {"switch_precision": float(_safe_div(tp, predicted.sum())),
          "switch_recall": float(_safe_div(tp, allowed.sum())),
          "switch_predicted": int(predicted.sum()), "switch_acceptable": int(allowed.sum())}


def frame_groups(frames: np.ndarray) -> np.ndarray:
  """Group ids of consecutive records that show the same observation frame (a branch-contrast pair, see
  data_pipeline/branch_contrast.py): (N,) int, a new id wherever the frame changes."""
  flat = np.asarray(frames).reshape(len(frames), -1)
  if len(flat) == 0:
    return np.zeros(0, np.int64)
  change = np.concatenate([[True], np.any(flat[1:] != flat[:-1], axis=1)])
  return np.cumsum(change) - 1


def branch_choice(pred, acceptable: np.ndarray, groups) -> dict[str, float]:
  """Goal use at bifurcations: records that share a frame (`groups`) each pair it with another child's goal.
  A record counts as right when the predicted action is acceptable toward its own goal and toward none of
  the other goals of its group (a forward both children accept says nothing about the choice). Groups of
  one record are skipped.

  A record is a test of goal use only when some action is acceptable toward its goal and toward no other
  goal of its group: the contrast builder keeps pairs whose *labels* differ, yet their acceptable sets can
  coincide (both children up-left of the frame: left and up acceptable to each, labelled left and up), and
  then no policy can be right. `branch_choice` is the share right of those testable records;
  `branch_choice_all` counts every record (so it is capped by `branch_testable`, their share), and
  `branch_pairs` is the number of groups."""
  pred, acc, groups = np.asarray(pred), np.asarray(acceptable, bool), np.asarray(groups)
  right, counted, testable, n_groups = 0, 0, 0, 0
  for g in np.unique(groups):
    idx = np.flatnonzero(groups == g)
    if len(idx) < 2:
      continue
    n_groups += 1
    for i in idx:
      others = [j for j in idx if j != i]
      alone = acc[i] & ~acc[others].any(axis=0)    # the actions only this record's goal accepts
      right += int(alone[pred[i]])
      testable += int(alone.any())
      counted += 1
  nan = float("nan")
  return {"branch_choice": right / testable if testable else nan,
          "branch_choice_all": right / counted if counted else nan,
          "branch_testable": testable / counted if counted else nan, "branch_pairs": float(n_groups)}
