"""Every config under experiments/ loads (every variant) without the training stack, and every training config
builds its model at tiny size; the project's configs are found from any working directory."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import pytest
from flax import nnx

from broncho_jax import configs

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HEAVY = ("flax", "optax", "orbax", "grain", "tensorflow_datasets", "tensorflow", "torch")

# Every config file with every variant (and, for the ablation, every arm) it accepts.
SPECS = [f"{name}.py:{v}" for name in ("reactive", "gnm", "vae", "world_model", "cyclegan") for v in
         ("paper", "small", "tiny")]
SPECS += [f"reactive.py:small,corpus={c}" for c in ("phantom", "phantoms", "phantoms_recovery", "phantoms_relabel")]
SPECS += ["reactive.py:cpu", "reactive.py:tiny_cpu", "reactive.py:cpu,corpus=phantoms_dense@6+phantoms_relabel@1"]
SPECS += [f"closed_loop_{name}.py:{v}" for name in ("phantom", "lens", "exvivo", "invivo", "ablations")
          for v in ("small", "paper", "tiny")]
SPECS += [f"critic_quality.py:{v}" for v in ("small", "tiny")] + ["critic_quality.py:small,vae=/v,dit=/d,bundle=/b"]
SPECS += [f"ablation_data_scaling.py:{arm},synthetic=/syn,untranslated=/raw"
          for arm in ("manual", "synthetic", "exvivo", "untranslated")]
SPECS += [f"hierarchy_curve.py:{v}" for v in ("small", "quick", "tiny")]
SPECS += ["reference.py:cpu", "reference.py:tiny_cpu,data_dir=/d"]


def test_spec_list_covers_every_experiment_file():
  files = {f for f in os.listdir(os.path.join(REPO, "experiments")) if f.endswith(".py")}
  assert files == {s.split(":")[0] for s in SPECS}


def test_loading_every_config_imports_no_training_library(tmp_path):
  """In a fresh interpreter, from a directory outside the repository: load every spec and every sweep()."""
  code = ("import json, sys\nfrom broncho_jax import configs\n"
          f"for spec in {SPECS!r}:\n"
          "  c = configs.load_config('experiments/' + spec)\n"
          "  assert c.to_dict()\n"
          "  m = configs.load_module('experiments/' + spec.split(':')[0])\n"
          "  if hasattr(m, 'sweep'): assert isinstance(m.sweep(), list)\n"
          f"print(json.dumps(sorted({{n.split('.')[0] for n in sys.modules}} & set({HEAVY!r}))))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert out.returncode == 0, out.stderr[-3000:]
  assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_a_heavy_import_in_a_config_would_be_seen(tmp_path):
  """The check above can fail: a config that imports flax is reported."""
  bad = tmp_path / "bad.py"
  bad.write_text("import ml_collections\nimport flax\n\ndef get_config(arg=None):\n"
                 "  return ml_collections.ConfigDict({'a': 1})\n")
  code = (f"import json, sys\nfrom broncho_jax import configs\nconfigs.load_config({str(bad)!r})\n"
          f"print(json.dumps(sorted({{n.split('.')[0] for n in sys.modules}} & set({HEAVY!r}))))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
  assert out.returncode == 0, out.stderr[-3000:]
  assert "flax" in json.loads(out.stdout.strip().splitlines()[-1])


def _tiny_model_config(spec: str):
  c = configs.load_config(configs.experiment_spec(*spec.split(":")))
  if c.task == "dit":   # no VAE run here: the latent shape of the tiny VAE config stands in for it
    vae = configs.load_config(configs.experiment_spec("vae.py", "tiny"))
    from broncho_jax.models import vae as vae_lib
    c.model.latent_shape = list(vae_lib.VAEConfig.from_dict(vae.model).latent_shape)
  return c


@pytest.mark.parametrize("spec", ["reactive.py:tiny", "reactive.py:tiny_cpu", "gnm.py:tiny", "vae.py:tiny", "world_model.py:tiny",
                                  "cyclegan.py:tiny", "ablation_data_scaling.py:manual"])
def test_every_training_config_builds_its_model(spec):
  from broncho_jax.train import tasks
  c = _tiny_model_config(spec)
  if spec.startswith("ablation"):   # the arms train the reactive agent: build it at tiny size
    c.model = configs.load_config(configs.experiment_spec("reactive.py", "tiny")).model
  model = tasks.get_task(c.task).build_model(c, nnx.Rngs(0))
  n = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
  assert n > 1000, f"{spec}: {n} parameters"


def test_project_paths_resolve_from_another_directory(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  assert configs.load_config("experiments/reactive.py:tiny").task == "reactive"
  assert os.path.isfile(configs.project_path("launch", "slurm", "train.sbatch"))
  with pytest.raises(FileNotFoundError):
    configs.load_config("experiments/no_such_config.py")


def test_reactive_corpus_mixture_and_branch_benchmark_scales():
  """Corpus weights follow their `@scale`s; the branch-choice benchmark takes its own scale (more pairs for a
  tighter figure) while the phantom benchmark keeps bench_scale."""
  c = configs.load_config("experiments/reactive.py:cpu,data_dir=D,corpus=phantoms_dense@6+phantoms_branches@4,"
                          "bench_scale=0.1,branches=1,branches_scale=0.5")
  assert [(m["name"], m["weight"]) for m in c.input.mixture] == [("phantoms_dense", 6.0), ("phantoms_branches", 4.0)]
  assert "phantoms_branches-scale4-seed0" in c.input.mixture[1]["path"]
  assert "branches_heldout-scale0p5-seed0" in c.evals.branches_heldout.mixture[0]["path"]
  assert "phantom_heldout-scale0p1-seed0" in c.evals.phantom_heldout.mixture[0]["path"]
  plain = configs.load_config("experiments/reactive.py:cpu,data_dir=D,bench_scale=0.1,branches=1")
  assert "branches_heldout-scale0p1-seed0" in plain.evals.branches_heldout.mixture[0]["path"]
