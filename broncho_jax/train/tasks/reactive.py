"""The short-term reactive agent (and the GNM baseline) as tasks of the shared trainer.

Imitation with cross-entropy on the expert's action (the paper's L_CE). Evaluation is the offline
protocol: a prediction is correct if it is in the acceptable set; precision/recall/F1 per benchmark and
domain (`broncho_jax.metrics.offline`). Inputs come from the grain pipeline of `data_pipeline.pipeline`.
"""
from __future__ import annotations

import copy
import logging

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from broncho_jax.metrics import offline
from broncho_jax.train import distributed


class ReactiveTask:
  name = "reactive"

  def __init__(self):
    self.class_weights = None   # set from config.loss by build_model; None is the paper's plain L_CE
    self.aux = {}               # aux target name -> (weight, scale); empty unless model.aux_targets names some

  def configure_loss(self, config) -> None:
    """`config.loss.class_weights`: one weight per action (empty: unweighted). The weighted mean
    sum_i w[y_i] CE_i / sum_i w[y_i] (torch's CrossEntropyLoss(weight=...)) lets a rare label such as
    switch (4-7% of expert steps) count for more without changing what the network outputs."""
    weights = list(config.get("loss", {}).get("class_weights", []) or [])
    if weights and len(weights) != int(config.model.num_actions):
      raise ValueError(f"loss.class_weights has {len(weights)} entries; the model has "
                       f"{config.model.num_actions} actions")
    if any(w < 0 for w in weights) or (weights and sum(weights) <= 0):
      raise ValueError(f"loss.class_weights must be non-negative and not all zero, got {weights}")
    self.class_weights = tuple(float(w) for w in weights) or None
    # Auxiliary targets (data_pipeline/sources.py, "auxiliary targets"): a masked mean squared error per head, on
    # targets divided by a scale so that both are O(1) (distance in units of `aux_distance_scale` steps,
    # translation in units of `aux_pose_scale_mm`; rotation vectors in radians already are), weighted beside the
    # cross-entropy.
    loss_cfg = config.get("loss", {})
    names = [n for n in str(config.model.get("aux_targets", "") or "").split("+") if n]
    self.aux = {}
    for name in names:
      weight = float(loss_cfg.get(f"aux_{name}_weight", 0.5))
      scale = float(loss_cfg.get("aux_distance_scale" if name == "distance" else "aux_pose_scale_mm", 10.0))
      if weight < 0 or scale <= 0:
        raise ValueError(f"loss.aux_{name}_weight must be >= 0 and its scale > 0, got {weight}, {scale}")
      self.aux[name] = (weight, scale)

  def build_model(self, config, rngs: nnx.Rngs) -> nnx.Module:
    from broncho_jax.models import reactive
    self.configure_loss(config)
    return reactive.ReactiveAgent(reactive.ReactiveConfig.from_dict(config.model.to_dict()), rngs=rngs)

  def logits(self, model, batch):
    return model(batch["obs"], batch["goal"])

  def aux_loss(self, outputs: dict, batch) -> tuple[jax.Array, dict]:
    """sum_k w_k * masked MSE_k over the rows whose target exists (batch["aux_valid"]), and each MSE."""
    valid = batch["aux_valid"].astype(jnp.float32)
    count = jnp.maximum(jnp.sum(valid), 1.0)
    total, metrics = jnp.float32(0.0), {}
    for name, (weight, scale) in self.aux.items():
      if name == "distance":
        target = batch["aux_distance"][:, None] / scale
      else:   # translation in scale-mm units, rotation vector in radians
        pose = batch["aux_pose"]
        target = jnp.concatenate([pose[:, :3] / scale, pose[:, 3:]], axis=-1)
      err = jnp.mean((outputs[name] - target) ** 2, axis=-1)
      mse = jnp.sum(valid * err) / count
      total = total + weight * mse
      metrics[f"aux_{name}_mse"] = mse
    return total, metrics

  def loss(self, model, batch, rng, train: bool):
    del rng  # dropout draws from the model's own RNG streams, carried in the train state
    model.train() if train else model.eval()
    aux_metrics = {}
    if self.aux:
      logits, outputs = model.with_aux(batch["obs"], batch["goal"])
    else:
      logits = self.logits(model, batch)
    labels = batch["action"]
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    if self.class_weights is None:
      loss = ce.mean()
    else:
      w = jnp.asarray(self.class_weights, ce.dtype)[labels]
      loss = jnp.sum(w * ce) / jnp.maximum(jnp.sum(w), 1e-12)
    if self.aux:
      extra, aux_metrics = self.aux_loss(outputs, batch)
      aux_metrics["ce"] = loss
      loss = loss + extra
    pred = jnp.argmax(logits, -1)
    in_set = jnp.take_along_axis(batch["acceptable"], pred[:, None], axis=1)[:, 0]
    return loss, {"accuracy": jnp.mean(pred == labels), "acceptable_accuracy": jnp.mean(in_set), **aux_metrics}

  def eval_outputs(self, model, batch) -> dict:
    model.eval()
    logits = self.logits(model, batch)
    return {"pred": jnp.argmax(logits, -1), "top5": jax.lax.top_k(logits, 5)[1]}

  def train_iterator(self, config, local_batch: int, process_index: int, process_count: int):
    from data_pipeline import pipeline
    cfg = _input_config(config, local_batch, process_index, process_count)
    # The training examples carry the auxiliary targets only when a head needs them (evals never do).
    with cfg.unlocked():
      cfg.aux_targets = bool(str(config.model.get("aux_targets", "") or ""))
    return iter(pipeline.make_pipeline(cfg, train=True))

  def evaluate(self, config, eval_fn) -> dict:
    """eval/<name>/{accuracy, precision_*, recall_*, f1_*, accuracy_shuffled_goal} for each entry of
    config.evals, and branch_choice for an entry with `branch_choice: True`."""
    from data_pipeline import pipeline
    out = {}
    for name, ev in config.get("evals", {}).items():
      cfg = _input_config(config, int(ev.get("batch_size", config.input.batch_size)), jax.process_index(),
                          jax.process_count())
      cfg.mixture = list(ev.mixture)
      split = ev.get("split", "val")
      cfg.val_fraction = float(ev.get("val_fraction", cfg.val_fraction))
      preds, accs, valids, kept = [], [], [], []
      try:
        batches = pipeline.make_pipeline(cfg, train=False, split=split)
      except (ValueError, FileNotFoundError) as e:
        # e.g. a small corpus whose trajectories all fell on the train side, or a benchmark not built yet: an
        # eval must not end an hour of training; the warning (and the missing eval/<name>/ keys) say it.
        logging.warning("skipping eval %s: %s", name, e)
        continue
      for i, batch in enumerate(batches):
        if ev.get("max_batches") and i >= int(ev.max_batches):
          break
        valid = batch.pop("valid")
        res = eval_fn({k: batch[k] for k in ("obs", "goal")})
        preds.append(np.asarray(res["pred"]))
        accs.append(batch["acceptable"])
        valids.append(valid)
        kept.append((batch["obs"], batch["goal"], valid))
      if not preds:
        continue
      # Each process read its own share of the set (padded to equal lengths, every host the same batches):
      # the scores are of the whole set, not of process 0's share.
      pred, acc, valid = distributed.gather_hosts((np.concatenate(preds), np.concatenate(accs),
                                                   np.concatenate(valids)))
      pred, acc = pred[valid], acc[valid]
      local_acc = np.concatenate([a[v] for a, v in zip(accs, valids)])
      res = offline.multilabel_prf(pred, acc)
      res["chance_accuracy"] = offline.chance_accuracy(acc)
      res.update(offline.switch_scores(pred, acc))
      res["accuracy_shuffled_goal"] = _shuffled_goal_accuracy(eval_fn, kept, local_acc)
      if ev.get("branch_choice", False):   # a branch-contrast set (data_pipeline/branch_contrast.py)
        # This process's share: a pair's two records are consecutive in it (frame_groups pairs them).
        frames = np.concatenate([o[v][:, -1] for o, _, v in kept])
        local_pred = np.concatenate([p[v] for p, v in zip(preds, valids)])
        res.update(offline.branch_choice(local_pred, local_acc, offline.frame_groups(frames)))
      out.update({f"eval/{name}/{k}": v for k, v in res.items()})
    return out


def _shuffled_goal_accuracy(eval_fn, kept, acceptable: np.ndarray, seed: int = 0) -> float:
  """Accuracy when every observation is paired with another instance's goal (a fixed permutation of the whole
  eval set), scored against the true acceptable sets. Close to `accuracy`: the policy barely reads its goal
  (it flies by the frame alone), which offline accuracy cannot show and closed-loop flights pay for at every
  switch and bifurcation. With several processes each permutes its own share and the hits are summed."""
  goals = np.concatenate([g[v] for _, g, v in kept])
  perm = np.random.default_rng(seed).permutation(len(goals))
  preds, start = [], 0
  for obs, goal, valid in kept:
    n = int(valid.sum())
    swapped = np.array(goal)
    swapped[valid] = goals[perm[start:start + n]]
    preds.append(np.asarray(eval_fn({"obs": obs, "goal": swapped})["pred"])[valid])
    start += n
  pred = np.concatenate(preds)
  hits = acceptable[np.arange(len(pred)), pred]
  total = distributed.gather_hosts(np.asarray([[hits.sum(), hits.size]], np.int64)).sum(axis=0)
  return float(total[0] / total[1])


class GNMTask(ReactiveTask):
  """GNM baseline: MobileNetV2-style encoders on stacked frames, same data and loss."""
  name = "gnm"

  def build_model(self, config, rngs: nnx.Rngs) -> nnx.Module:
    from broncho_jax.models import gnm
    self.configure_loss(config)
    return gnm.GNM(gnm.GNMConfig.from_dict(config.model.to_dict()), rngs=rngs)


def _input_config(config, local_batch: int, process_index: int, process_count: int):
  cfg = copy.deepcopy(config.input)
  cfg.batch_size = int(local_batch)
  cfg.shard_index, cfg.shard_count = int(process_index), int(process_count)
  cfg.seed = int(config.seed)
  return cfg
