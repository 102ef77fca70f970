"""One closed-loop experiment of the paper, from its config to tables and plots: `broncho eval --config ...`.

An experiment config (`experiments/closed_loop_*.py`) names a world (species, held-out tree seeds, targets,
appearance domain, respiration, lens contamination), the methods (expert oracle, GNM, ViNT = the reactive
agent alone, ours = the full hierarchy, or ablations of ours) and the trial seeds. Every method flies the
same targets with the same seeds in the same trees (`closed_loop.run_trials`, all targets of a tree batched
in one environment), so the paired t-tests by target compare like with like. The work directory gets
`closed_loop.json` / `closed_loop.md` (per-trial rows, mean +- SD, paired t-tests against the reference
method), the paper-style plots, `summary.json` and `decisions.jsonl` (each hierarchy trial's per-cycle decision
log). Every block (a method on one tree with one trial seed) is written to `trials/` when it ends, and a re-run
in the same work directory flies only the blocks not yet there (`trial_cache.py`).
"""
from __future__ import annotations

import logging
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from broncho_jax.eval import closed_loop, hierarchy, metrics, plots, policies, stats, trial_cache
from broncho_jax.sim import airway_gen, env as env_lib, lens
from broncho_jax.train import restore


def _targets(world, tree) -> list[str]:
  wanted = list(world.targets) if world.get("targets") else (
      list(airway_gen.DEFAULT_PHANTOM_TARGETS) if world.species == "human" else list(airway_gen.BOYDEN_SEGMENTS))
  env = env_lib.BronchoEnv(tree, _env_config(world))
  ok = []
  for t in wanted:  # a segment the planner cannot reach in this tree is not a target there
    try:
      env.plan_for(t)
      ok.append(t)
    except (RuntimeError, KeyError, ValueError) as e:
      logging.warning("tree %s: target %s skipped (%s)", tree.tree_id, t, e)
  return ok


def _env_config(world) -> env_lib.EnvConfig:
  return env_lib.EnvConfig(domain=str(world.get("domain", "phantom")),
                           respiration_amplitude=float(world.get("respiration_amplitude", 0.0)))


class LensContaminated:
  """The camera sees through a contaminated lens: a per-trial film (fixed for the trial) over every frame the
  policy gets. The simulator's pose, and the expert's metrics, are untouched."""

  def __init__(self, policy, seed: int, params: lens.LensParams = lens.LensParams()):
    self.policy, self.seed, self.params = policy, seed, params
    self._apply = jax.jit(jax.vmap(lens.lens_contamination, in_axes=(0, 0, None)))

  def bind(self, env) -> None:
    self.keys = jax.random.split(jax.random.fold_in(jax.random.key(self.seed), 991), len(env.plans))
    if hasattr(self.policy, "bind"):
      self.policy.bind(env)

  def trial_extras(self, i: int) -> dict:
    return self.policy.trial_extras(i) if hasattr(self.policy, "trial_extras") else {}

  def __call__(self, hist, goal, active):
    b, p = hist.shape[:2]
    frames = jnp.asarray(hist, jnp.float32).reshape((b * p,) + hist.shape[2:]) / 255.0
    keys = jnp.repeat(self.keys, p, axis=0)
    dirty = np.asarray(jnp.clip(self._apply(frames, keys, self.params) * 255.0 + 0.5, 0, 255)).astype(np.uint8)
    return self.policy(dirty.reshape(hist.shape), goal, active)


def _nodules(world, tree, results) -> dict[str, np.ndarray]:
  """Nodule targets (world.nodules lists segments): a nodule sits `nodule_offset_mm` beyond the end of the
  target segment along its axis, as a peripheral lesion just past the reachable airway."""
  out = {}
  for r in results:
    if r.target in tuple(world.get("nodules", ())):
      seg = tree.branches[airway_gen.plan_target_branches(tree, (r.target,))[r.target]]
      out[r.target] = np.asarray(seg.end) + float(world.get("nodule_offset_mm", 5.0)) * np.asarray(seg.direction)
  return out


def make_method(spec, critic=None):
  """(policy, history) of one method spec: kind expert | reactive | gnm | ours (+ ablation options)."""
  kind = spec.kind
  if kind == "expert":
    return policies.oracle_policy(), 1
  if kind in ("reactive", "gnm"):
    return policies.greedy_policy(spec.workdir)   # a run directory, or a bundle: what the robot would fly
  if kind == "ours":
    opts = dict(spec.get("options", {}))
    use_critic = opts.pop("critic", True)
    logits, history = policies.policy_logits(spec.workdir)
    ctl = hierarchy.HierarchicalController(logits, critic=critic if use_critic else None, **opts)
    return ctl, history
  raise ValueError(f"unknown method kind {kind!r}; use expert, reactive, gnm or ours")


def load_critic(config) -> tuple[Any, dict[str, Any]]:
  """(the world-model critic named by config.critic (VAE + DiT run directories) or None, the summary's
  `critic` entry). A run that is not there turns the critic off with a warning, as a missing method's run
  skips that method: the configs name default run directories (configs/closed_loop.py), and an experiment
  without a trained world model still flies every method, ours without its critic."""
  c = config.get("critic", None)
  dit, vae = (c.get("dit_workdir", "") or "", c.get("vae_workdir", "") or "") if c else ("", "")
  info: dict[str, Any] = {"enabled": False, "dit_workdir": dit, "vae_workdir": vae}
  if not dit:
    info["reason"] = "no dit_workdir configured"
    return None, info
  # The VAE may be left empty (the DiT run's config names its own); one that is named must be there.
  missing = [f"{name}: no trained run at {d!r}" for name, d in (("dit", dit), ("vae", vae))
             if (d or name == "dit") and not restore.is_run_dir(d)]
  if missing:
    info["reason"] = "; ".join(missing)
    logging.warning("critic off: %s", info["reason"])
    return None, info
  from broncho_jax.export import critic as critic_export
  critic = critic_export.load_critic(vae or None, dit, **dict(c.get("options", {})))
  return critic, {**info, "enabled": True}


def method_specs(methods) -> list[ml_collections.ConfigDict]:
  """The methods of an experiment config with attribute access. Why: a config's own methods are ConfigDicts,
  but `--config.methods='[...]'` on the command line gives plain dicts (parsed JSON), which failed on
  `spec.kind`. A method without a name or kind is refused with its position."""
  out = []
  for i, spec in enumerate(methods):
    spec = {"workdir": "", "options": {}, **dict(spec)}
    if not spec.get("name") or not spec.get("kind"):
      raise ValueError(f"config.methods[{i}] needs a name and a kind, got {spec}")
    out.append(ml_collections.ConfigDict(spec))
  return out


def run_experiment(config, workdir: str) -> dict[str, Any]:
  if config.get("runner", "") == "hierarchy_curve":   # experiments/hierarchy_curve.py: its own tables
    from broncho_jax.eval import curve
    return curve.run_curve(config, workdir, load_critic(config)[0])
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, "config.json"), "w") as f:
    f.write(config.to_json_best_effort(indent=2))
  world, t0 = config.world, time.time()
  critic, critic_info = load_critic(config)
  records: list[metrics.TrialRecord] = []
  skipped, sources, calls, components = [], {}, {}, {}
  resumed, decisions = [], []   # blocks read back from <workdir>/trials; per-trial decision logs
  if "reason" in critic_info and critic_info["dit_workdir"]:  # named but not there: said beside the methods
    skipped.append(f"critic: {critic_info['reason']}")
  for tree_seed in world.tree_seeds:
    tree = airway_gen.tree_for(world.species, int(tree_seed))
    targets = _targets(world, tree)
    for seed in config.seeds:
      for spec in method_specs(config.methods):
        source = spec.get("workdir", "")
        if spec.kind != "expert" and not (restore.is_run_dir(source) or policies.is_bundle_dir(source)):
          skipped.append(f"{spec.name}: no trained run or bundle at {source!r}")
          continue
        block = trial_cache.block_path(workdir, spec.name, tree.tree_id, int(seed))
        fp = trial_cache.fingerprint(spec, config, int(seed))
        results = trial_cache.load_block(block, fp)
        if results is not None:
          resumed.append(os.path.basename(block))
        else:
          policy, history = make_method(spec, critic)
          if world.get("lens_contamination", False) and spec.kind != "expert":
            policy = LensContaminated(policy, int(seed))
          t1 = time.time()
          results = closed_loop.run_trials(tree, targets, policy, history=history,
                                           max_steps=int(config.max_steps), seed=int(seed), keep_frames=True,
                                           cfg=_env_config(world),
                                           start_offset_mm=float(config.get("start_offset_mm", 0.0)))
          logging.info("%s on %s seed %s: %d trials in %.0f s", spec.name, tree.tree_id, seed, len(results),
                       time.time() - t1)
          trial_cache.save_block(block, results, fp)
        nodules = _nodules(world, tree, results)
        for r in results:
          ex = r.extras
          if "cycle_log" in ex:
            decisions.append({"method": spec.name, "tree": tree.tree_id, "seed": int(seed), "target": r.target,
                              "success": bool(r.success), "components": ex.get("components", {}),
                              "cycles": ex["cycle_log"]})
          records.append(metrics.record_from_trial(
              r, spec.name, seed=int(seed), condition=f"{tree.tree_id}/seed{seed}",
              dwell_s=float(config.get("dwell_s", 3.0)), compute_s=float(ex.get("compute_s", 0.0)),
              llm_wait_s=float(ex.get("llm_wait_s", 0.0)), nodule_mm=nodules.get(r.target)))
          for k, v in ex.get("sources", {}).items():
            sources.setdefault(spec.name, {}).setdefault(k, 0)
            sources[spec.name][k] += int(v)
          for comp, c in ex.get("components", {}).items():   # the decision log, summed over trials
            tot = components.setdefault(spec.name, {}).setdefault(comp, {"proposed": 0, "accepted": 0,
                                                                          "rejected": 0, "acceptable": 0})
            for k in ("proposed", "accepted", "rejected"):
              tot[k] += int(c[k])
            tot["acceptable"] += round((c["acceptable_when_accepted"] or 0.0) * c["accepted"])
          for k in ("llm_calls", "critic_calls"):
            calls.setdefault(spec.name, {}).setdefault(k, 0)
            calls[spec.name][k] += int(ex.get(k, 0))
  records = metrics.attach_expert(records)
  report = stats.write_report(records, workdir, reference=config.get("reference", None),
                              pair_on=("target", "seed", "condition"))
  figures = plots.plot_all(records, workdir)
  summary = {"experiment": config.name, "workdir": workdir, "seconds": round(time.time() - t0, 1),
             "skipped": sorted(set(skipped)), "figures": figures,
             "methods": {m: {k: v.get("mean") for k, v in agg.items()} for m, agg in report["aggregate"].items()}}
  summary["decision_sources"], summary["strategic_calls"] = sources, calls
  summary["critic"] = critic_info
  for comps in components.values():   # proposed, accepted, rejected, acceptable-when-accepted per component
    for c in comps.values():
      ok = c.pop("acceptable")
      c["acceptable_when_accepted"] = ok / c["accepted"] if c["accepted"] else None
  summary["components"] = components
  summary["resumed_blocks"] = sorted(resumed)
  summary["decision_logs"] = trial_cache.write_decision_logs(workdir, decisions) if decisions else None
  stats.write_json(os.path.join(workdir, "summary.json"), summary)
  return summary
