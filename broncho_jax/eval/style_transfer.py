"""How close CycleGAN's translated frames are to the true virtual view: SSIM and LPIPS against a baseline.

The simulator can render the virtual (CT-like) view of any pose, so every exploration triplet's post-action
frame has a ground truth in the target domain: the virtual view at the post-action pose. The synthetic
instances use the translated post frame as their virtual goal, so the question is whether translation brings
the frame closer to that view than the untranslated real frame already is. Reported: mean (and standard
deviation) SSIM (`metrics.ssim`, skimage's gaussian-weighted SSIM) and LPIPS (AlexNet, `metrics.lpips`) of
translated vs true virtual and of raw real vs true virtual, on held-out (validation-side) trajectories, plus
a PNG grid of real / translated / true virtual.

  broncho style-eval --workdir runs/cyclegan_small \
      --explore data/broncho_exploration/phantom-scale0p5-seed0/1.0.0 --n 256

The scores are metrics.image.quality_metrics (the CycleGAN trainer's periodic eval uses the same), the frames
data_pipeline.unpaired_input.paired_frames; this module restores a run, writes the report and the grid.
"""
from __future__ import annotations

import json
import os


import cv2
import numpy as np

from broncho_jax.metrics import image as image_metrics


def save_grid(path: str, real: np.ndarray, translated: np.ndarray, true_virtual: np.ndarray, n: int = 8,
              zoom: int = 2) -> str:
  """A PNG with one column per example and rows real / translated / true virtual."""
  n = min(n, len(real))
  rows = [np.concatenate(list(x[:n]), axis=1) for x in (real, translated, true_virtual)]
  grid = np.concatenate(rows, axis=0)
  grid = cv2.resize(grid, (grid.shape[1] * zoom, grid.shape[0] * zoom), interpolation=cv2.INTER_NEAREST)
  label_h = 14 * zoom // 2 + 6
  canvas = np.full((grid.shape[0], grid.shape[1] + 8 * label_h, 3), 255, np.uint8)
  canvas[:, 8 * label_h:] = grid
  for r, name in enumerate(("real", "translated", "true virtual")):
    y = r * real.shape[1] * zoom + real.shape[1] * zoom // 2
    cv2.putText(canvas, name, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * zoom, (0, 0, 0), 1, cv2.LINE_AA)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  cv2.imwrite(path, canvas[..., ::-1])
  return path


def evaluate_workdir(workdir: str, explore_path: str, *, n: int = 256, out_dir: str | None = None,
                     lpips_net: str = "alex", split: str = "val", batch_size: int = 32,
                     progress: bool = True) -> dict:
  """Loads the trained CycleGAN of `workdir`, scores `n` held-out triplets, writes style_transfer.json + grid PNG."""
  from broncho_jax.metrics import lpips
  from data_pipeline import synthesis
  from broncho_jax.train import restore
  from broncho_jax.train.tasks import cyclegan as task_lib
  from data_pipeline import unpaired_input
  config, _, cyclegan, step = restore.load_run(workdir, task="cyclegan", with_step=True)
  pairs = unpaired_input.paired_frames(explore_path, n, split=split, val_fraction=float(config.input.val_fraction),
                        split_salt=str(config.input.split_salt))
  translated = synthesis.translate_all(task_lib.make_translate_fn(cyclegan), pairs["post"], batch_size, progress)
  res = image_metrics.quality_metrics(pairs["post"], translated, pairs["true_virtual"], lpips.load_lpips(lpips_net))
  res.update({"step": step, "split": split, "lpips_net": lpips_net, "explore_path": explore_path})
  out_dir = out_dir or workdir
  res["grid"] = save_grid(os.path.join(out_dir, "style_transfer_grid.png"), pairs["post"], translated,
                          pairs["true_virtual"])
  with open(os.path.join(out_dir, "style_transfer.json"), "w") as f:
    json.dump(res, f, indent=2)
  return res


def run_from_args(args) -> dict:
  return evaluate_workdir(args.workdir, args.explore, n=args.n, out_dir=args.out_dir, lpips_net=args.lpips_net,
                          progress=not args.no_progress)
