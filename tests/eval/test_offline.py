import numpy as np
import pytest
from sklearn.metrics import precision_recall_fscore_support

from broncho_jax.metrics import offline


def _data(n=400, seed=0):
  rng = np.random.default_rng(seed)
  acc = np.zeros((n, 7), bool)
  for i in range(n):
    acc[i, rng.choice(7, rng.integers(1, 5), replace=False)] = True
  pred = np.where(rng.uniform(size=n) < 0.6, acc.argmax(1), rng.integers(0, 7, n))
  return pred, acc


@pytest.mark.parametrize("average", ["samples", "macro", "micro"])
def test_matches_scikit_learn(average):
  pred, acc = _data()
  ind = np.zeros_like(acc)
  ind[np.arange(len(pred)), pred] = True
  p, r, f, _ = precision_recall_fscore_support(acc, ind, average=average, zero_division=0)
  ours = offline.multilabel_prf(pred, acc)
  assert ours[f"precision_{average}"] == pytest.approx(p)
  assert ours[f"recall_{average}"] == pytest.approx(r)
  assert ours[f"f1_{average}"] == pytest.approx(f)


def test_hand_worked_case_and_chance():
  acc = np.zeros((2, 7), bool)
  acc[0, [0, 2]] = True   # forward or left
  acc[1, [6]] = True      # switch
  res = offline.multilabel_prf([2, 0], acc)
  assert res["accuracy"] == 0.5
  assert res["recall_samples"] == pytest.approx((0.5 + 0.0) / 2)
  assert offline.chance_accuracy(acc) == pytest.approx(1.5 / 7)
  with pytest.raises(ValueError, match="acceptable must be"):
    offline.multilabel_prf([0], acc)


def test_by_domain_splits():
  pred, acc = _data(60)
  dom = np.array(["phantom", "invivo"] * 30)
  res = offline.by_domain(pred, acc, dom)
  assert set(res) == {"phantom", "invivo"} and res["phantom"]["n"] == 30


def test_switch_scores_match_scikit_learn_on_the_switch_column():
  from sklearn.metrics import precision_score, recall_score
  pred, acc = _data(seed=3)
  ours = offline.switch_scores(pred, acc)
  # Switch is correct when predicted and acceptable: binary precision/recall of (pred == switch) vs acc[:, 6].
  assert ours["switch_precision"] == pytest.approx(precision_score(acc[:, 6], pred == 6, zero_division=0))
  assert ours["switch_recall"] == pytest.approx(recall_score(acc[:, 6], pred == 6, zero_division=0))
  assert ours["switch_predicted"] == int((pred == 6).sum()) and ours["switch_acceptable"] == int(acc[:, 6].sum())
