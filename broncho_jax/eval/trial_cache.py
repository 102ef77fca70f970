"""Per-block trial files of a closed-loop experiment: what makes `broncho eval` resume, and its decision logs.

Why: the hierarchy ablations fly 14 methods x 17 targets x 600 steps, about two hours on this 2-core CPU, and a
session (or a preempted accelerator job) can end anywhere in that. `experiment.run_experiment` flies one block
at a time (a method on one tree with one trial seed) and writes it here as soon as it ends; a re-run of the
same command in the same work directory reads every finished block back and flies only the rest.

A block is two files under `<workdir>/trials/`:
- `<method>__<tree>__seed<k>.json`: the per-trial scalars (target, success, generations, action count,
  endpoints), the summary's per-trial extras (decision sources, per-component counts, LLM and critic calls,
  compute and LLM waiting time), each trial's decision log (one entry per control cycle: which component
  decided, what each proposed, whether the executed action was in the expert's acceptable set), and the
  block's fingerprint;
- `<same>.npz`: each trial's action log and its final `metrics.SSIM_WINDOW` frames (all that the SSIM metric
  reads), concatenated with offsets; read back with `allow_pickle=False`.

The fingerprint hashes what decides a block's outcome: the method's spec, the world, the step limit and start
offset, the trial seed, the identity of the weights it flies (a bundle's manifest, or a run's newest
checkpoint step) and, for the hierarchy (the one kind that consults it), the critic's runs and weights. A block
whose fingerprint differs (a retrained run, a changed option) is flown again, never reused.
Code changes are not in it: after changing the simulator or an agent, fly into a fresh work directory.
"""
from __future__ import annotations

import hashlib
import json
import os
from typing import Any

import numpy as np

from broncho_jax.eval import closed_loop, metrics, stats
from broncho_jax.formats.bundle import MANIFEST_FILE
from broncho_jax.train import restore

# The extras the experiment summary reads, plus the decision log (cycle_log) that the issue asks for per trial.
_EXTRAS = ("sources", "components", "llm_calls", "critic_calls", "compute_s", "llm_wait_s", "cycle_log")
VERSION = 1


def _weights_identity(source: str) -> str:
  """What changes when the weights a method flies change: a bundle's manifest (SHA-256 of every file), or a
  run directory's newest checkpoint step."""
  if not source:
    return ""
  manifest = os.path.join(source, MANIFEST_FILE)
  if os.path.isfile(manifest):
    with open(manifest, "rb") as f:
      return hashlib.sha256(f.read()).hexdigest()
  return str(restore.latest_step(source))


def fingerprint(spec, config, seed: int) -> str:
  """SHA-256 over everything that decides a block (see the module docstring)."""
  spec = dict(spec.to_dict() if hasattr(spec, "to_dict") else spec)
  critic = config.get("critic", None)
  key = {"version": VERSION, "spec": spec, "world": config.world.to_dict(), "seed": int(seed),
         "max_steps": int(config.max_steps), "start_offset_mm": float(config.get("start_offset_mm", 0.0)),
         "weights": _weights_identity(str(spec.get("workdir", "") or ""))}
  if spec.get("kind") == "ours" and critic:   # only the hierarchy consults the critic: its runs and weights
    key["critic"] = critic.to_dict() if hasattr(critic, "to_dict") else dict(critic)
    key["critic_weights"] = [_weights_identity(str(critic.get(k, "") or "")) for k in ("dit_workdir", "vae_workdir")]
  return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()


def block_path(workdir: str, method: str, tree_id: str, seed: int) -> str:
  safe = lambda s: "".join(c if c.isalnum() or c in "-_." else "_" for c in str(s))  # noqa: E731
  return os.path.join(workdir, "trials", f"{safe(method)}__{safe(tree_id)}__seed{int(seed)}")


def _ragged(arrays: list[np.ndarray], dtype, shape_tail: tuple[int, ...]):
  """Concatenated rows and the offsets that split them again (npz holds no object arrays)."""
  offsets = np.cumsum([0] + [len(a) for a in arrays]).astype(np.int64)
  flat = np.concatenate(arrays) if arrays and offsets[-1] else np.zeros((0,) + shape_tail, dtype)
  return flat.astype(dtype), offsets


def save_block(path: str, results: list[closed_loop.TrialResult], fp: str) -> None:
  """Writes the block's two files atomically (a temporary name, then rename): an interrupted write leaves
  no half block that a resume would trust."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  logs = [np.asarray(r.action_log if r.action_log is not None else np.zeros(0), np.int32) for r in results]
  frames = [np.asarray(r.frames[-metrics.SSIM_WINDOW:], np.uint8) if r.frames is not None else None
            for r in results]
  has_frames = all(f is not None for f in frames) and bool(frames)
  arrays = {}
  arrays["actions"], arrays["action_offsets"] = _ragged(logs, np.int32, ())
  if has_frames:
    arrays["frames"], arrays["frame_offsets"] = _ragged(frames, np.uint8, frames[0].shape[1:])
  arrays["endpoints"] = np.stack([np.asarray(r.endpoint, np.float64) for r in results]).reshape(len(results), 3)
  arrays["expert_endpoints"] = np.stack([np.asarray(r.expert_endpoint, np.float64)
                                         for r in results]).reshape(len(results), 3)
  trials = [{"target": r.target, "success": bool(r.success), "wrong_branch": bool(r.wrong_branch),
             "max_generation": int(r.max_generation), "terminal_generation": int(r.terminal_generation),
             "actions": int(r.actions), "extras": {k: r.extras[k] for k in _EXTRAS if k in r.extras}}
            for r in results]
  with open(path + ".npz.tmp", "wb") as f:
    np.savez_compressed(f, **arrays)
  with open(path + ".json.tmp", "w") as f:
    json.dump(stats.jsonable({"fingerprint": fp, "has_frames": has_frames, "trials": trials}), f, allow_nan=False)
  os.replace(path + ".npz.tmp", path + ".npz")
  os.replace(path + ".json.tmp", path + ".json")   # last: the json's presence marks a whole block


def load_block(path: str, fp: str) -> list[closed_loop.TrialResult] | None:
  """The block's trials if both files are there and were flown under `fp`; None otherwise (fly it again).
  A file that cannot be read is an error naming it, not a silent refly: it may be the only copy of an hour."""
  if not (os.path.isfile(path + ".json") and os.path.isfile(path + ".npz")):
    return None
  try:
    with open(path + ".json") as f:
      meta = json.load(f)
  except (OSError, ValueError) as e:
    raise ValueError(f"{path}.json: unreadable trial block ({e}); move it away to fly the block again") from e
  if meta.get("fingerprint") != fp:
    return None
  try:
    with np.load(path + ".npz", allow_pickle=False) as z:
      data = {k: z[k] for k in z.files}
  except (OSError, ValueError) as e:
    raise ValueError(f"{path}.npz: unreadable trial block ({e}); move it away to fly the block again") from e
  trials = meta.get("trials")
  if not isinstance(trials, list) or len(data["endpoints"]) != len(trials):
    raise ValueError(f"{path}.json: field 'trials' does not match {path}.npz's {len(data['endpoints'])} rows")
  out = []
  for i, t in enumerate(trials):
    a0, a1 = data["action_offsets"][i], data["action_offsets"][i + 1]
    frames = None
    if meta.get("has_frames"):
      f0, f1 = data["frame_offsets"][i], data["frame_offsets"][i + 1]
      frames = data["frames"][f0:f1]
    out.append(closed_loop.TrialResult(
        target=str(t["target"]), success=bool(t["success"]), wrong_branch=bool(t["wrong_branch"]),
        max_generation=int(t["max_generation"]), terminal_generation=int(t["terminal_generation"]),
        actions=int(t["actions"]), endpoint=data["endpoints"][i], expert_endpoint=data["expert_endpoints"][i],
        frames=frames, action_log=data["actions"][a0:a1], extras=dict(t.get("extras", {}))))
  return out


def write_decision_logs(workdir: str, rows: list[dict[str, Any]]) -> str:
  """`<workdir>/decisions.jsonl`: one line per trial (method, tree, seed, target, success) with its per-cycle
  decision log and per-component summary, for the trials whose policy keeps one (the hierarchy's)."""
  path = os.path.join(workdir, "decisions.jsonl")
  with open(path + ".tmp", "w") as f:
    for row in rows:
      f.write(json.dumps(stats.jsonable(row), allow_nan=False) + "\n")
  os.replace(path + ".tmp", path)
  return path
