"""`broncho demo`: the simulated airway world end to end on the default phantom.

Builds the default phantom, plans the 17 targets and flies the expert oracle to them (batched, geometry
only), renders the flight to one target in both styles, and writes into the output directory:
`contact_sheet.png` (real and virtual views along the path), `flight.gif`, `contamination_ssim.png`
(clean vs lens-contaminated views with their SSIM) and `summary.json` with the figures.
"""
from __future__ import annotations

import json
import os
import time

import cv2
import imageio.v2 as imageio
import jax
import numpy as np

from broncho_jax.sim import airway_gen, appearance as appearance_lib, artifacts, env as env_lib
from broncho_jax.sim import expert_flights, render, reports
from broncho_jax.metrics.ssim import ssim_batch


def _log(msg: str) -> None:
  print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _upscale(img_u8: np.ndarray, factor: int = 3) -> np.ndarray:
  return cv2.resize(img_u8, (img_u8.shape[1] * factor, img_u8.shape[0] * factor), interpolation=cv2.INTER_LINEAR)


def _label(img: np.ndarray, text: str) -> np.ndarray:
  img = img.copy()
  cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
  return img


def flight_frames(flights: expert_flights.FlightSet, index: int, seed: int = 0):
  """Real frames of one expert flight and, per step, the virtual view of the subgoal being pursued."""
  valid = np.flatnonzero(flights.records["valid"][index])
  pos, rot = flights.records["position"][index][valid], flights.records["rotation"][index][valid]
  real = reports.render_real(flights.scene, pos, rot, appearance_lib.appearance_for_domain("phantom", seed), seed)
  plan = flights.plans[index]
  keys = jax.random.split(jax.random.key(seed), plan.num_subgoals)
  goals, _ = render.render_frames(flights.scene, plan.subgoal_positions, plan.subgoal_rotations,
                                  appearance_lib.virtual_appearance(), keys, style="virtual")
  goal_per_step = np.asarray(goals)[flights.records["subgoal"][index][valid]]
  return real, goal_per_step, flights.records["action"][index][valid], flights.records["generation"][index][valid]


def write_contact_sheet(path: str, real, goals, actions, generations, columns: int = 8) -> None:
  idx = np.linspace(0, len(real) - 1, columns).astype(int)
  to_u8 = lambda x: (np.clip(x, 0, 1) * 255).astype(np.uint8)  # noqa: E731
  top = [_label(_upscale(to_u8(real[i])), f"t={i} g{generations[i]}") for i in idx]
  bottom = [_label(_upscale(to_u8(goals[i])), "virtual") for i in idx]
  sheet = np.concatenate([np.concatenate(top, 1), np.concatenate(bottom, 1)], 0)
  cv2.imwrite(path, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))


def write_flight_gif(path: str, real, goals, actions, every: int = 1) -> None:
  names = ["fwd", "back", "left", "right", "up", "down", "switch"]
  frames = []
  for i in range(0, len(real), every):
    pair = np.concatenate([real[i], goals[i]], 1)
    frames.append(_label(_upscale((np.clip(pair, 0, 1) * 255).astype(np.uint8), 2), names[int(actions[i])]))
  imageio.mimsave(path, frames, duration=0.08, loop=0)


def write_contamination_figure(path: str, flights, every: int = 6, seed: int = 0) -> dict:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  positions, rotations, traj = reports.flight_poses(flights, every)
  clean = reports.render_real(flights.scene, positions, rotations,
                              appearance_lib.appearance_for_domain("phantom", seed), seed)
  lens_keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), 991), len(flights.plans))[traj]
  dirty = np.asarray(jax.vmap(artifacts.lens_contamination, in_axes=(0, 0, None))(clean, lens_keys,
                                                                                  artifacts.LensParams()))
  scores = np.asarray(ssim_batch(clean, dirty))
  fig, axes = plt.subplots(2, 5, figsize=(12, 4.6))
  picks = np.linspace(0, len(clean) - 1, 4).astype(int)
  for col, i in enumerate(picks):
    axes[0, col].imshow(clean[i]); axes[0, col].set_title("clean", fontsize=8)
    axes[1, col].imshow(dirty[i]); axes[1, col].set_title(f"contaminated, SSIM {scores[i]:.2f}", fontsize=8)
    axes[0, col].axis("off"); axes[1, col].axis("off")
  gs = axes[0, 4].get_gridspec()
  for ax in axes[:, 4]:
    ax.remove()
  hist = fig.add_subplot(gs[:, 4])
  hist.hist(scores, bins=25, color="#b55")
  hist.axvline(0.59, color="k", ls="--", label="paper 0.59")
  hist.set_xlabel("SSIM clean vs contaminated"); hist.legend(fontsize=8)
  hist.set_title(f"mean {scores.mean():.3f} (n={len(scores)})", fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return {"ssim_mean": float(scores.mean()), "n": int(len(scores))}


def run_demo(out: str = "runs/demo", target: str = "RB10", seed: int = 0) -> dict:
  os.makedirs(out, exist_ok=True)
  cfg = env_lib.EnvConfig()
  _log("building the default phantom and planning the 17 targets")
  tree = airway_gen.default_phantom()
  tree.save_json(os.path.join(out, "phantom_tree.json"))
  _log(f"{len(tree)} branches, max generation {tree.max_generation()}; flying the expert to every target")
  flights = expert_flights.fly_expert(tree, cfg=cfg)
  summary = {"oracle": flights.summary(cfg)}
  _log(f"expert reached {summary['oracle']['reached']}/{summary['oracle']['total']} targets, "
       f"{summary['oracle']['penetrations']} penetrations")
  index = [p.target for p in flights.plans].index(target)
  _log(f"rendering the flight to {target}")
  real, goals, actions, gens = flight_frames(flights, index, seed)
  write_contact_sheet(os.path.join(out, "contact_sheet.png"), real, goals, actions, gens)
  write_flight_gif(os.path.join(out, "flight.gif"), real, goals, actions, every=2)
  _log("measuring clean vs lens-contaminated SSIM")
  summary["contamination"] = write_contamination_figure(os.path.join(out, "contamination_ssim.png"), flights,
                                                        seed=seed)
  summary["flight"] = {"target": target, "steps": int(len(real)), "max_generation": int(gens.max())}
  with open(os.path.join(out, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  _log(f"wrote {out}/contact_sheet.png, flight.gif, contamination_ssim.png, summary.json")
  return summary
