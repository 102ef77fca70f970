"""How close CycleGAN's translated frames are to the true virtual view: SSIM and LPIPS against a baseline.

The simulator can render the virtual (CT-like) view of any pose, so every exploration triplet's post-action
frame has a ground truth in the target domain: the virtual view at the post-action pose. The synthetic
instances use the translated post frame as their virtual goal, so the question is whether translation brings
the frame closer to that view than the untranslated real frame already is. Reported: mean (and standard
deviation) SSIM (`sim.ssim`, skimage's gaussian-weighted SSIM) and LPIPS (AlexNet, `models.lpips`) of
translated vs true virtual and of raw real vs true virtual, on held-out (validation-side) trajectories, plus
a PNG grid of real / translated / true virtual.

  python -m broncho_jax.eval.style_transfer_eval --workdir runs/cyclegan_small \
      --explore data/broncho_exploration/phantom-scale0p5-seed0/1.0.0 --n 256
"""
from __future__ import annotations

import json
import os
from typing import Callable

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from broncho_jax.sim.ssim import ssim_batch


def paired_frames(explore_path: str, n: int, *, split: str = "val", val_fraction: float = 0.1,
                  split_salt: str = "", seed: int = 0) -> dict[str, np.ndarray]:
  """Up to `n` triplets of one split of an exploration dataset (a seeded sample, in record order):
  {"pre", "post": real uint8 frames, "true_virtual": virtual views rendered at the post poses}."""
  from data_pipeline import unpaired_input
  if n < 1:
    raise ValueError(f"n must be >= 1, got {n}")
  post, owners = unpaired_input.read_field(explore_path, "post/image", split, val_fraction, split_salt)
  pre, _ = unpaired_input.read_field(explore_path, "pre/image", split, val_fraction, split_salt)
  poses, _ = unpaired_input.read_field(explore_path, "post/pose", split, val_fraction, split_salt)
  pick = np.sort(np.random.default_rng(seed).permutation(len(post))[:n])
  trees = np.asarray([str(owners[i]["tree_id"]) for i in pick])
  virtual = np.empty((len(pick),) + post.shape[1:], np.uint8)
  for tree in np.unique(trees):
    sel = np.flatnonzero(trees == tree)
    virtual[sel] = unpaired_input.render_at_poses(str(tree), poses[pick[sel]], "virtual")
  return {"pre": pre[pick], "post": post[pick], "true_virtual": virtual}


def translate_all(translate: Callable[[np.ndarray], np.ndarray], images: np.ndarray, batch_size: int = 32,
                  progress: bool = True, desc: str = "translate") -> np.ndarray:
  """uint8 frames through a batched translator in fixed-size batches (the last one padded: one compile)."""
  out = []
  for start in tqdm(range(0, len(images), batch_size), desc=desc, disable=not progress):
    chunk = images[start:start + batch_size]
    pad = batch_size - len(chunk)
    if pad:
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
    out.append(np.asarray(translate(chunk))[:batch_size - pad])
  return np.concatenate(out)


@jax.jit
def _ssim_pairs(a_uint8, b_uint8):
  return ssim_batch(a_uint8.astype(jnp.float32) / 255.0, b_uint8.astype(jnp.float32) / 255.0)


def ssim_scores(a_uint8: np.ndarray, b_uint8: np.ndarray, batch_size: int = 64) -> np.ndarray:
  return np.concatenate([np.asarray(_ssim_pairs(a_uint8[i:i + batch_size], b_uint8[i:i + batch_size]))
                         for i in range(0, len(a_uint8), batch_size)])


def lpips_scores(a_uint8: np.ndarray, b_uint8: np.ndarray, params, batch_size: int = 64) -> np.ndarray:
  from broncho_jax.models import lpips
  fn = jax.jit(lpips.lpips_distance)
  return np.concatenate([np.asarray(fn(params, a_uint8[i:i + batch_size] / 255.0, b_uint8[i:i + batch_size] / 255.0))
                         for i in range(0, len(a_uint8), batch_size)])


def quality_metrics(real: np.ndarray, translated: np.ndarray, true_virtual: np.ndarray,
                    lpips_params=None) -> dict[str, float]:
  """Mean / std SSIM (higher = closer) and, with LPIPS weights, LPIPS (lower = closer) of translated and raw
  real frames against the true virtual views; `*_gain` is translated minus raw (SSIM) or raw minus translated
  (LPIPS), positive when translation helps; `*_win_rate` the share of frames where it does."""
  if not real.shape == translated.shape == true_virtual.shape:
    raise ValueError(f"shapes differ: real {real.shape}, translated {translated.shape}, virtual {true_virtual.shape}")
  s_tr, s_raw = ssim_scores(translated, true_virtual), ssim_scores(real, true_virtual)
  out = {"n": int(len(real)), "ssim_translated": float(s_tr.mean()), "ssim_raw": float(s_raw.mean()),
         "ssim_translated_std": float(s_tr.std()), "ssim_raw_std": float(s_raw.std()),
         "ssim_gain": float((s_tr - s_raw).mean()), "ssim_win_rate": float(np.mean(s_tr > s_raw))}
  if lpips_params is not None:
    l_tr, l_raw = lpips_scores(translated, true_virtual, lpips_params), lpips_scores(real, true_virtual, lpips_params)
    out.update({"lpips_translated": float(l_tr.mean()), "lpips_raw": float(l_raw.mean()),
                "lpips_translated_std": float(l_tr.std()), "lpips_raw_std": float(l_raw.std()),
                "lpips_gain": float((l_raw - l_tr).mean()), "lpips_win_rate": float(np.mean(l_tr < l_raw))})
  return out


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
  from broncho_jax.models import lpips
  from broncho_jax.train.tasks import cyclegan as task_lib
  model, step = task_lib.restore_model(workdir)
  config = task_lib.load_config(workdir)
  pairs = paired_frames(explore_path, n, split=split, val_fraction=float(config.input.val_fraction),
                        split_salt=str(config.input.split_salt))
  translated = translate_all(task_lib.make_translate_fn(model), pairs["post"], batch_size, progress)
  res = quality_metrics(pairs["post"], translated, pairs["true_virtual"], lpips.load_lpips(lpips_net))
  res.update({"step": step, "split": split, "lpips_net": lpips_net, "explore_path": explore_path})
  out_dir = out_dir or workdir
  res["grid"] = save_grid(os.path.join(out_dir, "style_transfer_grid.png"), pairs["post"], translated,
                          pairs["true_virtual"])
  with open(os.path.join(out_dir, "style_transfer.json"), "w") as f:
    json.dump(res, f, indent=2)
  return res


def main(argv: list[str] | None = None) -> int:
  import argparse
  p = argparse.ArgumentParser(description="CycleGAN translation quality vs the true virtual view (SSIM, LPIPS)")
  p.add_argument("--workdir", required=True, help="CycleGAN training work directory")
  p.add_argument("--explore", required=True, help="built exploration dataset directory")
  p.add_argument("--n", type=int, default=256, help="held-out triplets to score")
  p.add_argument("--out-dir", default=None, help="default: the work directory")
  p.add_argument("--lpips-net", default="alex")
  p.add_argument("--no-progress", action="store_true")
  args = p.parse_args(argv)
  res = evaluate_workdir(args.workdir, args.explore, n=args.n, out_dir=args.out_dir, lpips_net=args.lpips_net,
                         progress=not args.no_progress)
  print(json.dumps(res))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
