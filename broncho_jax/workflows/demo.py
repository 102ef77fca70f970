"""`broncho demo`: the whole loop, data to robot, on a 2-core CPU in minutes. Re-running reuses every stage.

  1. data    demonstrations in a family of training phantoms (`demos_phantoms`, human trees 1, 2, ...);
  2. train   the reactive agent's CPU variant (`cpu`: conv encoder), briefly, through the shared trainer
             (resumes if interrupted);
  3. export  a runtime bundle (jax.export step + weights + manifest);
  4. fly     the thin runtime flies the simulated scope in the default phantom (tree seed 0, which the
             training corpus never saw) to a few targets, with the hierarchy on: preop guidance, LLM guidance
             through the oracle-backed simulated provider, the consensus (and the critic if the bundle has
             one); every flight is recorded in the dataset schema and read back. Two pilots fly: the bundle
             this demo just trained, and the committed reference agent (`bundles/reference/`, trained by the
             README's command for up to two hours), so the report shows what a brief training gives beside
             what the training system gives;
  5. report  the paper's metrics for the runtime's flights beside the expert oracle's (success, max
             generation, actions, procedure time, SSIM best pair of the final frames, endpoint distance,
             lateral/forward rates), report.md + plots + a flight video (real view | virtual subgoal).
A brief CPU training does not make a good pilot: the report says what it measured, whatever that is.
"""
from __future__ import annotations

import json
import os
import time

import cv2
import imageio.v2 as imageio
import numpy as np

DEMO_TARGETS = ("RB1", "RB4", "LB10")


def _log(msg: str) -> None:
  print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _stage_data(out: str, scale: float) -> dict:
  from data_pipeline import build
  _log(f"1/5 data: demos_phantoms at scale {scale} (reused if built)")
  return build.build("demos_phantoms", scale, os.path.join(out, "data"), progress=True)


def _stage_train(out: str, scale: float, steps: int) -> str:
  from broncho_jax import configs
  from broncho_jax.train import loop, tasks
  workdir = os.path.join(out, "reactive")
  cfg = configs.load_config(configs.experiment_spec(
      "reactive.py", f"cpu,data_dir={os.path.join(out, 'data')},scale={scale},corpus=phantoms"))
  cfg.train.steps, cfg.train.ckpt_every, cfg.train.eval_every = steps, max(steps // 4, 1), 0
  cfg.opt.warmup_steps = min(int(cfg.opt.warmup_steps), steps // 10)
  cfg.evals = {}
  done = os.path.join(workdir, "checkpoints", str(steps))
  if os.path.isdir(done):
    _log(f"2/5 train: reusing {workdir} (step {steps})")
    return workdir
  _log(f"2/5 train: reactive agent (cpu variant), {steps} steps (resumes from the last checkpoint)")
  loop.train(cfg, workdir, tasks.get_task(cfg.task), progress=True)
  return workdir


def _stage_export(out: str, run: str) -> str:
  from broncho_jax import export
  bundle = os.path.join(out, "bundle")
  if os.path.exists(os.path.join(bundle, "manifest.json")):
    _log(f"3/5 export: reusing {bundle}")
    return bundle
  _log("3/5 export: bundle for the runtime")
  export.export_bundle(run, bundle, overwrite=True)
  return bundle


def _stage_fly(out: str, bundle: str, targets, max_steps: int, pilot: str = "demo") -> list[dict]:
  from broncho_jax.runtime import run
  results = []
  for t in targets:
    _log(f"4/5 fly: runtime, {pilot} pilot -> {t} (hierarchy on, simulated time)")
    record_dir = os.path.join(out, "recorded") if pilot == "demo" else os.path.join(out, "recorded", pilot)
    summary = run.run_bundle(bundle, "sim", "sim", t, 0.0, False, max_steps, strategic="full",
                             record_dir=record_dir, status=True, key_estop=False)
    results.append(summary)
  return results


def _expert_trials(targets, max_steps: int):
  from broncho_jax.eval import closed_loop, policies
  from broncho_jax.sim import airway_gen
  return closed_loop.run_trials(airway_gen.default_phantom(), list(targets), policies.oracle_policy(),
                                max_steps=max_steps, keep_frames=True)


def _records(pilots: dict[str, list[dict]], experts) -> list:
  """TrialRecords of the expert and of every pilot's runtime flights (method "<pilot> (runtime)")."""
  from broncho_jax.eval import metrics
  out = []
  for e in experts:
    out.append(metrics.record_from_trial(e, "expert"))
  for pilot, flights in pilots.items():
    out.extend(_pilot_records(pilot, flights, experts))
  return metrics.attach_expert(out)


def _pilot_records(pilot: str, flights: list[dict], experts) -> list:
  from broncho_jax.eval import metrics
  from broncho_jax.formats import recorded
  out = []
  for f, e in zip(flights, experts):
    ep = recorded.read_episode(f["episode_dir"])
    acts = ep["executed_action"][ep["executed_action"] >= 0] if "executed_action" in ep else ep["action"]
    out.append(metrics.TrialRecord(
        target=e.target, method=f"{pilot} (runtime)", success=bool(f["reached"]), max_generation=int(f["max_generation"]),
        actions=np.asarray(acts), target_generation=e.terminal_generation, frames=ep["observation/image"],
        endpoint_mm=ep["observation/pose"][-1, :3], compute_s=float(f.get("wall_s", 0.0)),
        llm_wait_s=float(f["llm_wait_s"])))   # the LLM answers' latencies the runtime summary sums (simulated here)
  return out


def reference_bundle() -> str | None:
  """The committed reference agent's bundle, if this checkout has it."""
  from broncho_jax import configs
  path = configs.project_path("bundles", "reference")
  return path if os.path.isfile(os.path.join(path, "manifest.json")) else None


def write_flight_video(path: str, episode_dir: str, fps: int = 8) -> str:
  from broncho_jax.formats import recorded
  ep = recorded.read_episode(episode_dir)
  names = ["fwd", "back", "left", "right", "up", "down", "switch"]
  frames = []
  for img, goal, a in zip(ep["observation/image"], ep["observation/goal"], ep["action"]):
    pair = cv2.resize(np.concatenate([img, goal], 1), None, fx=3, fy=3, interpolation=cv2.INTER_LINEAR)
    cv2.putText(pair, names[int(a)] if 0 <= a < 7 else "hold", (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (255, 255, 255), 1, cv2.LINE_AA)
    frames.append(pair)
  try:
    imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
  except (ValueError, RuntimeError, ImportError):   # no ffmpeg backend: fall back to a GIF
    path = os.path.splitext(path)[0] + ".gif"
    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
  return path


def run_demo(out: str = "runs/demo", targets=DEMO_TARGETS, *, scale: float = 0.2, steps: int = 400,
             max_steps: int = 400) -> dict:
  from broncho_jax.eval import plots, stats
  t0 = time.time()
  os.makedirs(out, exist_ok=True)
  data = _stage_data(out, scale)
  run = _stage_train(out, scale, steps)
  bundle = _stage_export(out, run)
  pilots = {"demo": _stage_fly(out, bundle, targets, max_steps)}
  ref = reference_bundle()
  if ref is None:
    _log("4/5 fly: no reference bundle in this checkout (bundles/reference/): only the demo's pilot flies")
  else:
    pilots["reference"] = _stage_fly(out, ref, targets, max_steps, pilot="reference")
  flights = pilots["demo"]
  _log("5/5 report: expert reference flights, metrics, plots, video")
  experts = _expert_trials(targets, max_steps)
  records = _records(pilots, experts)
  report = stats.write_report(records, out, reference="demo (runtime)")
  figures = plots.plot_all(records, out)
  video = write_flight_video(os.path.join(out, "flight.mp4"), flights[0]["episode_dir"])
  keys = ("target", "reached", "actions", "max_generation", "stop_reason", "episode_dir")
  summary = {"data": {k: data[k] for k in ("dataset", "instances", "episodes")}, "run": run, "bundle": bundle,
             "reference_bundle": ref,
             "flights": [{k: f.get(k) for k in keys} | {"target": t, "pilot": pilot}
                         for pilot, fl in pilots.items() for f, t in zip(fl, targets)],
             "metrics": {m: {k: v.get("mean") for k, v in agg.items()} for m, agg in report["aggregate"].items()},
             "figures": figures, "video": video, "seconds": round(time.time() - t0, 1)}
  with open(os.path.join(out, "report.md"), "w") as f:
    f.write("# broncho demo\n\nThe whole loop on a 2-core CPU: data -> brief training -> export -> runtime flights "
            "with the hierarchy on, in the default phantom (never in the training corpus).\n\n")
    f.write("Pilots: `demo` is the agent this run trained briefly; `reference` is the committed reference "
            "bundle (bundles/reference/, the README's training command).\n\n")
    f.write("| pilot | target | reached | actions | max generation | stop |\n|---|---|---|---|---|---|\n")
    for fl in summary["flights"]:
      f.write(f"| {fl['pilot']} | {fl['target']} | {fl['reached']} | {fl['actions']} | {fl['max_generation']} | "
              f"{fl['stop_reason']} |\n")
    f.write("\n" + open(os.path.join(out, "closed_loop.md")).read().split("\n", 1)[1])
    f.write(f"\nVideo: `{os.path.basename(video)}`. Plots: " +
            ", ".join(f"`{os.path.basename(p)}`" for p in figures.values()) + "\n")
  with open(os.path.join(out, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2, default=str)
  _log(f"done in {summary['seconds']} s: {out}/report.md")
  return summary
