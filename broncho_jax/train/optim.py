"""Optimisers and learning-rate schedules from a config: AdamW/Adam, warmup + cosine, clipping.

The learning rate is applied last and may be scaled per replica (`lr_scale`), which is how vmapped replicas
train with different learning rates in one step: AdamW with lr = base * scale is exactly the chain below with
its updates multiplied by `scale` (decoupled weight decay is scaled by the learning rate in both).
"""
from __future__ import annotations

import optax


def schedule(cfg) -> optax.Schedule:
  """opt.schedule: 'cosine' (linear warmup from 0, then cosine to opt.final_lr_frac), 'constant' (+ warmup) or
  'linear_decay' (CycleGAN's n_epochs + n_epochs_decay: constant for the first opt.decay_start_frac of the
  steps, default half, then linear to 0 at the last step; no warmup).

  opt.steps_per_decay_unit > 1 steps the schedule in whole units (ViNT steps per epoch).
  """
  total = int(cfg.total_steps)
  warmup = int(cfg.get("warmup_steps", 0))
  unit = max(int(cfg.get("steps_per_decay_unit", 1)), 1)
  base = float(cfg.lr)
  if cfg.get("schedule", "cosine") == "cosine":
    sched = optax.warmup_cosine_decay_schedule(0.0, base, max(warmup, 0), max(total, warmup + 1),
                                               end_value=base * float(cfg.get("final_lr_frac", 0.0)))
  elif cfg.schedule == "constant":
    sched = optax.join_schedules([optax.linear_schedule(0.0, base, max(warmup, 1)), optax.constant_schedule(base)],
                                 [max(warmup, 1)]) if warmup else optax.constant_schedule(base)
  elif cfg.schedule == "linear_decay":
    frac = float(cfg.get("decay_start_frac", 0.5))
    if not 0.0 <= frac < 1.0:
      raise ValueError(f"opt.decay_start_frac must be in [0, 1), got {frac}")
    hold = int(round(total * frac))
    sched = optax.join_schedules([optax.constant_schedule(base),
                                  optax.linear_schedule(base, 0.0, max(total - hold, 1))], [hold])
  else:
    raise ValueError(f"unknown schedule {cfg.schedule!r}; use 'cosine', 'constant' or 'linear_decay'")
  if unit == 1:
    return sched
  return lambda count: sched((count // unit) * unit)


def make_optimizer(cfg) -> optax.GradientTransformation:
  """opt.name: 'adamw' | 'adam'; opt.b1, opt.b2, opt.eps, opt.weight_decay, opt.clip_norm (0 = off)."""
  parts = []
  if float(cfg.get("clip_norm", 0.0)) > 0:
    parts.append(optax.clip_by_global_norm(float(cfg.clip_norm)))
  name = cfg.get("name", "adamw")
  if name not in ("adamw", "adam"):
    raise ValueError(f"unknown optimizer {name!r}; use 'adamw' or 'adam'")
  parts.append(optax.scale_by_adam(b1=float(cfg.get("b1", 0.9)), b2=float(cfg.get("b2", 0.999)),
                                   eps=float(cfg.get("eps", 1e-8))))
  if name == "adamw" and float(cfg.get("weight_decay", 0.0)) > 0:
    parts.append(optax.add_decayed_weights(float(cfg.weight_decay)))
  parts.append(optax.scale_by_learning_rate(schedule(cfg)))
  return optax.chain(*parts)
