"""The runtime imports none of flax, optax, orbax, grain, tensorflow_datasets -- in a fresh interpreter."""
import ast
import json
import os
import pkgutil
import subprocess
import sys

import broncho_jax.runtime as runtime_pkg

FORBIDDEN = ("flax", "optax", "orbax", "grain", "tensorflow_datasets", "tensorflow")
RUNTIME_DIR = os.path.dirname(runtime_pkg.__file__)
REPO = os.path.dirname(os.path.dirname(RUNTIME_DIR))


def _fresh(code: str) -> list[str]:
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=240,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert out.returncode == 0, out.stderr[-3000:]
  return json.loads(out.stdout.strip().splitlines()[-1])


_REPORT = ("bad = sorted({m.split('.')[0] for m in sys.modules} & set(%r)); print(json.dumps(bad))" % (FORBIDDEN,))


def test_import_broncho_jax_runtime_alone():
  assert _fresh("import json, sys; import broncho_jax.runtime; " + _REPORT) == []


def test_every_runtime_module_and_a_loaded_bundle_step(mem_bundle):
  """All submodules, the simulator modules the sim robot pulls in, and one policy step of a real bundle."""
  modules = sorted(m.name for m in pkgutil.iter_modules([RUNTIME_DIR]))
  code = ("import importlib, json, sys, numpy as np\n"
          f"for m in {modules!r}: importlib.import_module('broncho_jax.runtime.' + m)\n"
          "import broncho_jax.sim.env, broncho_jax.sim.airway_gen, broncho_jax.sim.render\n"
          "from broncho_jax.runtime import load_bundle\n"
          f"b = load_bundle({mem_bundle!r})\n"
          "z = np.full((64, 85, 3), 100, np.uint8)\n"
          "logits, topk = b.policy.step(z, z, True)\n"
          "assert logits.shape == (7,) and topk.shape == (5,)\n" + _REPORT)
  assert _fresh(code) == []


def test_no_runtime_source_imports_a_training_module():
  """Also the imports inside functions (lazy ones), which an import test only sees when they run."""
  banned = FORBIDDEN + ("broncho_jax.export", "broncho_jax.train", "broncho_jax.eval", "data_pipeline.build",
                        "data_pipeline.pipeline", "broncho_jax.models")
  for name in sorted(os.listdir(RUNTIME_DIR)):
    if not name.endswith(".py"):
      continue
    with open(os.path.join(RUNTIME_DIR, name)) as f:
      tree = ast.parse(f.read())
    for node in ast.walk(tree):
      targets = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
      for t in targets:
        assert not any(t == b or t.startswith(b + ".") for b in banned), f"{name} imports {t}"
