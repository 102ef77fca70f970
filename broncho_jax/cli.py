"""The `broncho` command: parses arguments and dispatches to the library. No logic lives here."""
from __future__ import annotations

import argparse
import contextlib
import json
import sys

# Where results go: the real stdout. While a command runs, stdout is redirected to stderr, so what libraries
# print (TFDS's "Downloading and preparing ...", progress) never mixes with the JSON a script parses.
_OUT = sys.stdout


def _emit(text: str) -> None:
  _OUT.write(text + "\n")
  _OUT.flush()


def _print(result: dict, as_json: bool) -> None:
  if as_json:
    _emit(json.dumps(result))
  else:
    for k, v in result.items():
      _emit(f"{k}: {v}")


def _cmd_demo(args) -> int:
  if args.sim_only:
    from broncho_jax.workflows import demo_sim as demo
    summary = demo.run_demo(args.out, target=args.targets.split(",")[0])
  else:
    from broncho_jax.workflows import demo as demo_pipeline
    summary = demo_pipeline.run_demo(args.out, tuple(args.targets.split(",")), scale=args.scale, steps=args.steps)
  _emit(json.dumps(summary, indent=2, default=str))
  return 0


def _cmd_sim(args) -> int:
  from broncho_jax.sim import reports
  if args.sim_cmd == "oracle":
    result = reports.oracle_report()
    if args.json:
      result = {k: result[k] for k in ("reached", "total", "penetrations", "max_generation")}
    _print(result, args.json)
  elif args.sim_cmd == "contamination-ssim":
    result = reports.contamination_ssim(every=args.every)
    _print({k: result[k] for k in ("ssim_mean", "n")} if args.json else result, args.json)
  elif args.sim_cmd == "tree":
    from broncho_jax.sim import airway_gen, mesh_io
    make = airway_gen.make_porcine_tree if args.species == "porcine" else airway_gen.make_human_tree
    tree = make(args.seed)
    if args.out.endswith(".json"):
      tree.save_json(args.out)
    else:
      mesh_io.export_tree_mesh(tree, args.out)
    _emit(json.dumps({"branches": len(tree), "max_generation": tree.max_generation(), "out": args.out}))
  return 0


def _cmd_bench(args) -> int:
  if args.what == "render":
    from broncho_jax.bench import render as bench_render
    result = bench_render.render_benchmark(batch=args.batch)
  elif args.what == "policy":
    from broncho_jax.bench import policy as bench_policy
    result = bench_policy.benchmark_policy(torch_reference={"auto": None, "on": True, "off": False}[args.torch])
  elif args.what == "train":
    from broncho_jax.bench import policy as bench_policy
    result = bench_policy.benchmark_train_variants(batch=args.batch)
  elif args.what == "runtime":
    from broncho_jax.bench import runtime as bench_runtime
    result = bench_runtime.benchmark_runtime([b for b in args.bundle.split(",") if b], steps=args.steps)
  elif args.what == "data":
    from broncho_jax.bench import data as bench
    result = bench.data_benchmark()
  elif args.what == "critic":
    from broncho_jax.bench import critic as bench_critic
    result = bench_critic.benchmark_critic(args.vae, args.dit, ddim_steps=args.ddim_steps)
  elif args.what == "accelerator":
    from broncho_jax.bench import accelerator as bench_accelerator
    result = bench_accelerator.benchmark_accelerator(quick=args.quick)
  else:
    raise SystemExit(f"unknown benchmark {args.what!r}")
  _emit(json.dumps(result))
  return 0


def _cmd_data(args) -> int:
  if args.data_cmd == "list":
    from data_pipeline import corpus
    _emit(json.dumps({"scale": args.scale, "budgets": corpus.corpus_budgets(args.scale),
                      "datasets": {n: s.description for n, s in corpus.DATASETS.items()}}))
    return 0
  from data_pipeline import build
  result = build.build(args.dataset, args.scale, args.data_dir, seed=args.seed, source=args.source,
                       progress=not args.no_progress, keep_shards=args.keep_shards, rebuild=args.rebuild)
  _emit(json.dumps(result))
  return 0


def _cmd_train(args) -> int:
  from broncho_jax import configs
  from broncho_jax.train import loop, tasks
  config = configs.apply_overrides(configs.load_config(args.config), args.overrides)
  result = loop.train(config, args.workdir, tasks.get_task(config.task), progress=not args.no_progress)
  _emit(json.dumps({"step": result["step"], "workdir": args.workdir, **result["metrics"]}))
  return 0


def _cmd_eval(args) -> int:
  from broncho_jax import configs
  from broncho_jax.eval import experiment
  config = configs.apply_overrides(configs.load_config(args.config), args.overrides)
  if config.get("kind", "") == "critic_quality":   # experiments/critic_quality.py: not a closed-loop experiment
    from broncho_jax.eval import critic_quality
    _emit(json.dumps(critic_quality.run(config, args.workdir)))
    return 0
  _emit(json.dumps(experiment.run_experiment(config, args.workdir)))
  return 0


def _cmd_export(args) -> int:
  from broncho_jax import export
  critic = None
  if args.critic_dit:
    from broncho_jax.export import critic as critic_export
    critic = critic_export.load_critic(args.critic_vae, args.critic_dit, ddim_steps=args.critic_ddim_steps)
  batch = "b" if args.batch == "b" else int(args.batch)
  manifest = export.export_bundle(args.workdir, args.out, platforms=tuple(args.platforms.split(",")),
                                  batch_size=batch, overwrite=args.overwrite, critic=critic,
                                  quantize=args.quantize)
  _emit(json.dumps({"bundle": args.out, "files": sorted(manifest.get("files", {})),
                    "format_version": manifest.get("format_version")}))
  return 0


def _cmd_run(args) -> int:
  from broncho_jax.runtime import run
  hw = dict(record_dir=args.record_dir, port=args.port, baudrate=args.baud, device=args.device, video=args.video,
            goals_dir=args.goals_dir, seed=args.seed)
  if args.teleop:
    run.teleop_session(args.robot, args.camera, args.target, args.dwell, domain=args.domain or "phantom",
                       json_out=args.json, stream=_OUT, **hw)
    return 0
  if not args.bundle:
    raise SystemExit("broncho run needs --bundle DIR (or --teleop)")
  summary = run.run_bundle(args.bundle, args.robot, args.camera, args.target, args.dwell, args.json, args.max_steps,
                           strategic=args.strategic, status=not args.no_status,
                           allow_jax_mismatch=args.allow_jax_mismatch, domain=args.domain, stream=_OUT, **hw)
  return 1 if summary.get("aborted") else 0     # an error cut the run short (run_bundle printed the reason)


def _cmd_job(args) -> int:
  """The subcommands whose module brings its own arguments (`add_arguments`) and entry (`run_from_args`)."""
  import importlib
  _emit(json.dumps(importlib.import_module(_JOBS[args.cmd][0]).run_from_args(args), default=str))
  return 0


# ------------------------------------------------------------------------------------------ job arguments
# Defined here, not in the job modules, so that building the parser imports no training library (`broncho run`
# must start without flax).
def _flight_report_arguments(ap: argparse.ArgumentParser) -> None:
  ap.add_argument("--run", required=True, help="a reactive or GNM run directory (config.json + checkpoints)")
  ap.add_argument("--max-steps", type=int, default=400)
  ap.add_argument("--targets", default="", help="comma-separated (default: the 17 segmental targets)")
  ap.add_argument("--json", default="", help="also write the whole report here")
  ap.add_argument("--quantize", default=None, choices=("float32", "bf16", "int8"),
                  help="fly the exported step's weights in this format (default: the training model as trained)")

def _dagger_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--run", required=True, help="trained reactive/GNM work directory")
  p.add_argument("--out", required=True, help="root directory of the recorded episodes (must not hold them yet)")
  p.add_argument("--trees", default="1,2,3,4", help="phantom-family tree seeds (comma-separated)")
  p.add_argument("--beta", type=float, default=0.0, help="chance per step of executing the expert's action")
  p.add_argument("--max-steps", type=int, default=250)
  p.add_argument("--seed", type=int, default=0)

def _dagger_loop_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--config", required=True, help="the reactive training config (round 0's run; --config.x=v ok)")
  p.add_argument("--workdir", required=True, help="rounds' runs, recordings and dagger.json go here")
  p.add_argument("--data-dir", required=True, help="where each round's recordings are built as a user dataset")
  p.add_argument("--rounds", type=int, default=2)
  p.add_argument("--round-steps", type=int, default=3000, help="fine-tuning steps per round")
  p.add_argument("--trees", default="1,2,3,4,5,6", help="phantom-family tree seeds flown each round")
  p.add_argument("--beta", type=float, default=0.5, help="round 1's chance per step of the expert's action")
  p.add_argument("--beta-decay", type=float, default=0.5, help="beta multiplies by this each round")
  p.add_argument("--max-steps", type=int, default=300, help="steps per collection flight")
  p.add_argument("--dagger-weight", type=float, default=0.0, help="mixture weight of each round's recordings "
                 "(0: the config mixture's total weight)")
  p.add_argument("--eval-targets", default="", help="held-out phantom targets flown after each round "
                 "(comma-separated; empty: all 17; 'none': no held-out flights)")
  p.add_argument("--eval-steps", type=int, default=400)
  p.add_argument("--seed", type=int, default=0)

def _reference_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--config", required=True, help="the recipe (experiments/reference.py:cpu,data_dir=D; "
                 "--config.x=v ok)")
  p.add_argument("--workdir", required=True, help="rounds' runs, recordings, dagger.json and reference.json")
  p.add_argument("--out", default="", help="bundle directory the last round is exported to (empty: no export)")

def _style_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--workdir", required=True, help="CycleGAN training work directory")
  p.add_argument("--explore", required=True, help="built exploration dataset directory")
  p.add_argument("--n", type=int, default=256, help="held-out triplets to score")
  p.add_argument("--out-dir", default=None, help="default: the work directory")
  p.add_argument("--lpips-net", default="alex")
  p.add_argument("--no-progress", action="store_true")

def _synth_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--cyclegan", required=True, help="CycleGAN training work directory (config.json + checkpoints)")
  p.add_argument("--explore", required=True, help="built exploration dataset directory (with dataset_info.json)")
  p.add_argument("--data-dir", required=True)
  p.add_argument("--batch-size", type=int, default=32)
  p.add_argument("--no-progress", action="store_true")

def _scaling_arguments(p: argparse.ArgumentParser) -> None:
  p.add_argument("--workdir", required=True)
  p.add_argument("--data-dir", required=True, help="where the demos/benchmark datasets were built")
  p.add_argument("--synthetic", required=True, help="path of the synthetic dataset (`broncho synthesize`)")
  p.add_argument("--untranslated", default="", help="optional control: synthesis with the identity (raw goals)")
  p.add_argument("--scale", type=float, default=0.5)
  p.add_argument("--steps", type=int, default=400)
  p.add_argument("--batch-size", type=int, default=32)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--no-progress", action="store_true")


def _sweep_arguments(p: argparse.ArgumentParser) -> None:
  from broncho_jax.workflows import sweep   # standard library only at import
  sweep.add_arguments(p)


# name -> (module with run_from_args(args), help, the parser's arguments)
_JOBS = {
    "sweep": ("broncho_jax.workflows.sweep", "expand an experiment's sweep() into runs (local, SLURM array, k8s "
              "JobSets)", _sweep_arguments),
    "flight-report": ("broncho_jax.eval.flight_report", "a trained run flown to the held-out phantom's targets, "
                      "every action scored against the expert", _flight_report_arguments),
    "dagger": ("broncho_jax.workflows.dagger", "DAgger: a trained agent flies training phantoms, the expert labels "
               "the visited states (recorded episodes)", _dagger_arguments),
    "dagger-loop": ("broncho_jax.workflows.dagger_loop", "iterated DAgger in one command: rounds of fly -> expert "
                    "labels -> aggregate -> fine-tune, with closed-loop figures per round", _dagger_loop_arguments),
    "reference": ("broncho_jax.workflows.reference", "the reference agent from nothing in one command: datasets, "
                  "behaviour cloning, the DAgger schedule, export (experiments/reference.py)",
                  _reference_arguments),
    "synthesize": ("broncho_jax.workflows.synthesis", "synthetic phantom instances from a trained CycleGAN run",
                   _synth_arguments),
    "style-eval": ("broncho_jax.eval.style_transfer", "CycleGAN translation quality vs the true virtual view "
                   "(SSIM, LPIPS)", _style_arguments),
    "data-scaling": ("broncho_jax.workflows.data_scaling", "the data-scaling ablation (paper Fig. S14)",
                     _scaling_arguments),
}


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="broncho", description=__doc__)
  sub = p.add_subparsers(dest="cmd", required=True)

  demo = sub.add_parser("demo", help="the whole loop: data, training, export, runtime flights, report (minutes on "
                                      "a laptop CPU; re-running reuses what is built)")
  demo.add_argument("--out", default="runs/demo", help="output directory (re-running reuses it)")
  demo.add_argument("--targets", default="RB1,RB4,LB10", help="segments the runtime flies to (comma-separated)")
  demo.add_argument("--scale", type=float, default=0.2, help="demonstration corpus scale (fraction of the paper's)")
  demo.add_argument("--steps", type=int, default=400, help="training steps of the reactive agent (cpu variant)")
  demo.add_argument("--sim-only", action="store_true", help="only the simulated world: expert flights, renders, "
                    "contamination SSIM")
  demo.set_defaults(fn=_cmd_demo)

  sim = sub.add_parser("sim", help="simulated airway world: trees, oracle, artifacts")
  sim_sub = sim.add_subparsers(dest="sim_cmd", required=True)
  o = sim_sub.add_parser("oracle", help="fly the expert oracle to the 17 default phantom targets")
  o.add_argument("--json", action="store_true")
  c = sim_sub.add_parser("contamination-ssim", help="mean SSIM, clean vs lens-contaminated views of the same poses")
  c.add_argument("--json", action="store_true")
  c.add_argument("--every", type=int, default=4, help="sample every N-th expert pose")
  t = sim_sub.add_parser("tree", help="write a procedural airway tree (.json, or a mesh .ply/.stl/.obj)")
  t.add_argument("--species", choices=("human", "porcine"), default="human")
  t.add_argument("--seed", type=int, default=0)
  t.add_argument("--out", required=True)
  sim.set_defaults(fn=_cmd_sim)

  data = sub.add_parser("data", help="datasets: build the corpus at a scale, or a user's recorded episodes")
  data_sub = data.add_subparsers(dest="data_cmd", required=True)
  d = data_sub.add_parser("build", help="build one dataset (resumable; JSON on stdout)")
  d.add_argument("--dataset", required=True, help="a name from `broncho data list`, or 'all'")
  d.add_argument("--scale", type=float, default=0.05, help="fraction of the paper's instance counts")
  d.add_argument("--data-dir", default="data", help="TFDS data directory (shards are cached under _shards/)")
  d.add_argument("--seed", type=int, default=0)
  d.add_argument("--source", default=None, help="directory of recorded episodes (dataset 'user')")
  d.add_argument("--keep-shards", action="store_true", help="keep the generation shards after writing")
  d.add_argument("--rebuild", action="store_true",
                 help="delete the dataset (and its shards) and generate it again, e.g. after a generator change")
  d.add_argument("--no-progress", action="store_true")
  d_list = data_sub.add_parser("list", help="dataset names and their instance budgets at a scale")
  d_list.add_argument("--scale", type=float, default=1.0)
  data.set_defaults(fn=_cmd_data)

  train = sub.add_parser("train", help="train a model family; extra --config.a.b=value flags override the config")
  train.add_argument("--config", required=True, help="experiments/FILE.py[:arg], a file with get_config(arg)")
  train.add_argument("--workdir", required=True, help="run directory: config.json, metrics.jsonl, checkpoints "
                                                      "(resumes automatically if it holds one)")
  train.add_argument("--no-progress", action="store_true")
  train.set_defaults(fn=_cmd_train)

  ex = sub.add_parser("export", help="a trained run -> a runtime bundle (jax.export functions, weights, manifest)")
  ex.add_argument("--workdir", required=True, help="the training run directory")
  ex.add_argument("--out", required=True, help="bundle directory to write")
  ex.add_argument("--platforms", default="cpu", help="comma-separated jax.export platforms, e.g. cpu,cuda")
  ex.add_argument("--batch", default="1", help="batch size of the exported step, or 'b' for a symbolic batch")
  ex.add_argument("--overwrite", action="store_true")
  ex.add_argument("--quantize", default="float32", choices=("float32", "bf16", "int8"),
                  help="weight format of the exported step (int8: the head's Dense layers and wide pointwise convs)")
  ex.add_argument("--critic-dit", default=None, help="world-model (DiT) run of the critic, exported beside the policy")
  ex.add_argument("--critic-vae", default=None, help="VAE run of the critic (default: the DiT run's own)")
  ex.add_argument("--critic-ddim-steps", type=int, default=4)
  ex.set_defaults(fn=_cmd_export)

  rn = sub.add_parser("run", help="the runtime: fly a robot with an exported bundle (records the episode)")
  rn.add_argument("--bundle", help="bundle directory from `broncho export`")
  rn.add_argument("--robot", choices=("sim", "serial"), default="sim")
  rn.add_argument("--camera", choices=("sim", "device", "video"), default="sim")
  rn.add_argument("--target", default="RB1")
  rn.add_argument("--dwell", type=float, default=3.0, help="seconds after each motion (0: simulated time)")
  rn.add_argument("--max-steps", type=int, default=600)
  rn.add_argument("--record-dir", default="runs/recorded")
  rn.add_argument("--port", help="serial port of the robot controller")
  rn.add_argument("--baud", type=int, default=115200)
  rn.add_argument("--device", default=0, help="camera index or path for --camera device")
  rn.add_argument("--video", help="video file for --camera video")
  rn.add_argument("--goals-dir", help="subgoal images of a user's plan (sorted by name)")
  rn.add_argument("--strategic", choices=("preop", "full"), default=None,
                  help="add the strategic agent: preop guidance, or full (preop + simulated LLM + critic; sim only)")
  rn.add_argument("--seed", type=int, default=0)
  rn.add_argument("--domain", default=None)
  rn.add_argument("--json", action="store_true", help="end with one JSON line")
  rn.add_argument("--no-status", action="store_true", help="no live status line")
  rn.add_argument("--allow-jax-mismatch", action="store_true")
  rn.add_argument("--teleop", action="store_true", help="keyboard teleoperation, recorded as a demonstration")
  rn.set_defaults(fn=_cmd_run)

  ev = sub.add_parser("eval", help="a closed-loop experiment of the paper: tables, t-tests and plots in --workdir "
                      "(or experiments/critic_quality.py: the world-model critic's quality)")
  ev.add_argument("--config", required=True, help="experiments/closed_loop_*.py[:arg] or critic_quality.py[:arg]")
  ev.add_argument("--workdir", required=True)
  ev.add_argument("--no-progress", action="store_true", help="accepted for sweep launchers; trials log at INFO")
  ev.set_defaults(fn=_cmd_eval)

  for name, (_, text, add_arguments) in _JOBS.items():
    job = sub.add_parser(name, help=text)
    add_arguments(job)
    job.set_defaults(fn=_cmd_job)

  bench = sub.add_parser("bench", help="benchmarks, JSON on stdout")
  bench.add_argument("what", choices=("render", "policy", "train", "runtime", "data", "critic",
                                              "accelerator"))
  bench.add_argument("--bundle", default="", help="runtime: comma-separated bundles (default: the paper-size "
                     "agent exported float32 and int8)")
  bench.add_argument("--steps", type=int, default=100, help="runtime: timed control steps per bundle")
  bench.add_argument("--vae", default=None, help="critic: trained VAE run (default: random init; latency is the same)")
  bench.add_argument("--dit", default=None, help="critic: trained world-model (DiT) run")
  bench.add_argument("--ddim-steps", type=int, default=4)
  bench.add_argument("--batch", type=int, default=64)
  bench.add_argument("--torch", choices=("auto", "on", "off"), default="auto",
                     help="policy: time the PyTorch eager baseline beside ours (auto: when torch is importable)")
  bench.add_argument("--quick", action="store_true",
                     help="accelerator: tiny/small sizes and few steps, a CPU smoke test of a few minutes")
  bench.add_argument("--json", action="store_true", help="accepted for scripts: every benchmark prints JSON")
  bench.set_defaults(fn=_cmd_bench)
  return p


def main(argv=None) -> int:
  if argv is None:   # a real command line (not a call from Python): run on mimalloc, see allocator.py
    from broncho_jax import allocator
    allocator.reexec_with_allocator("broncho_jax.cli", sys.argv[1:])
  parser = build_parser()
  args, unknown = parser.parse_known_args(argv)
  # `--config.x.y=v` overrides belong to the commands that load a config; anything else unknown is an error as usual.
  args.overrides = [u for u in unknown if u.startswith("--config.")]
  rest = [u for u in unknown if not u.startswith("--config.")]
  if rest or (args.overrides and args.cmd not in ("train", "eval", "dagger-loop", "reference")):
    parser.error(f"unrecognized arguments: {' '.join(rest or args.overrides)}")
  global _OUT
  _OUT = sys.stdout
  with contextlib.redirect_stdout(sys.stderr):
    return args.fn(args)


if __name__ == "__main__":
  sys.exit(main())
