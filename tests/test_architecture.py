"""The house rules over the import graph (docs/architecture.md, "Layers"): every import statement of the package,
lazy ones inside functions included, read with `ast` (nothing is imported), checked against the layer table.

- an import points down a rank, or stays inside its own unit (a rank-0 leaf, or one package);
- no cycle between units;
- no loose module at the package root beyond the rank-0 leaves;
- the runtime imports formats, agents, sim (the simulated robot and camera only) and rank-0 leaves, nothing
  else of ours, and nothing it reaches does either (transitively: the agents it imports must not pull in a
  model);
- configs (broncho_jax/configs and every file under experiments/) import ml_collections, the standard library
  and rank-0 leaves only; torch appears only in the bench package and the checkpoint importer.
"""
from __future__ import annotations

import ast
import collections
import os
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("broncho_jax", "data_pipeline")

# The layer table of docs/architecture.md: unit -> rank. A unit is a root leaf module or a package.
RANKS = {
    **{f"broncho_jax.{m}": 0 for m in ("actions", "configs", "allocator", "timing", "constants", "formats",
                                       "metrics")},
    "broncho_jax.sim": 1,
    "data_pipeline": 2, "broncho_jax.models": 2,
    "broncho_jax.train": 3, "broncho_jax.agents": 3,
    "broncho_jax.export": 4, "broncho_jax.runtime": 4,
    "broncho_jax.eval": 5,
    "broncho_jax.workflows": 6, "broncho_jax.bench": 6,
    "broncho_jax.cli": 7,
}
ROOT_LEAVES = {u.split(".")[1] for u, r in RANKS.items() if r == 0} | {"cli", "__init__"}
RUNTIME_MAY_IMPORT = {u for u, r in RANKS.items() if r == 0} | {"broncho_jax.agents", "broncho_jax.sim",
                                                                  "broncho_jax.runtime"}
RUNTIME_SIM_MODULES = {"broncho_jax.runtime.robots", "broncho_jax.runtime.run"}   # the simulated robot and camera
TORCH_ALLOWED = ("broncho_jax.bench", "broncho_jax.models.torch_import")
CONFIG_LIBRARIES = {"ml_collections", "__future__"} | set(sys.stdlib_module_names)


def _modules(top: str, prefix: str) -> dict[str, str]:
  out = {}
  for dirpath, dirnames, files in os.walk(os.path.join(REPO, top)):
    dirnames[:] = [d for d in dirnames if d != "__pycache__"]
    for f in files:
      if f.endswith(".py"):
        path = os.path.join(dirpath, f)
        name = os.path.relpath(path, REPO)[:-3].replace(os.sep, ".")
        out[name[:-len(".__init__")] if name.endswith(".__init__") else name] = path
  return {k: v for k, v in out.items() if k.startswith(prefix)}


MODULES = {**_modules("broncho_jax", "broncho_jax"), **_modules("data_pipeline", "data_pipeline")}


def imported_names(path: str, module: str) -> set[str]:
  """Every module name an import statement of the file names (absolute; relative ones resolved)."""
  with open(path) as f:
    tree = ast.parse(f.read(), path)
  package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
  names = set()
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      names.update(a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        parts = package.split(".")[:len(package.split(".")) - node.level + 1]
        base = ".".join(parts + ([base] if base else []))
      names.add(base)
      names.update(f"{base}.{a.name}" for a in node.names)   # `from pkg import module`
  return names


def _internal(name: str) -> str | None:
  while name and name not in MODULES:
    name = name.rpartition(".")[0]
  return name or None


def unit(module: str) -> str:
  parts = module.split(".")
  return ".".join(parts[:2]) if parts[0] == "broncho_jax" and len(parts) > 1 else parts[0]


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
  """module -> the internal modules it imports."""
  # `from broncho_jax import actions` also names the package itself, whose __init__ is empty (checked below).
  return {m: {t for t in map(_internal, imported_names(p, m)) if t and t not in (m, "broncho_jax")}
          for m, p in MODULES.items()}


def test_every_unit_has_a_rank_and_no_loose_root_module():
  assert imported_names(MODULES["broncho_jax"], "broncho_jax") == set(), "broncho_jax/__init__.py must import nothing"
  loose = sorted(m for m in MODULES if m.count(".") == 1 and m.startswith("broncho_jax.")
                 and os.path.basename(MODULES[m]) != "__init__.py" and m.split(".")[1] not in ROOT_LEAVES)
  assert loose == [], f"loose modules at the package root (give them a package): {loose}"
  unranked = sorted({unit(m) for m in MODULES} - set(RANKS) - {"broncho_jax"})
  assert unranked == [], f"units missing from the layer table: {unranked}"


def test_imports_point_down_only(graph):
  up = []
  for m, targets in graph.items():
    for t in targets:
      a, b = unit(m), unit(t)
      if a == b or b == "broncho_jax":
        continue
      if RANKS.get(b, 99) > RANKS.get(a, -1) or (RANKS.get(b) == RANKS.get(a) and RANKS.get(a) != 0):
        up.append(f"{m} -> {t} ({a}: {RANKS.get(a)} -> {b}: {RANKS.get(b)})")
  assert up == [], "imports that do not point down:\n" + "\n".join(sorted(up))


def test_no_cycle_between_units(graph):
  edges = collections.defaultdict(set)
  for m, targets in graph.items():
    edges[unit(m)].update(unit(t) for t in targets if unit(t) != unit(m))
  cycles, state = [], {}

  def visit(u, stack):
    state[u] = "open"
    for v in sorted(edges[u]):
      if state.get(v) == "open":
        cycles.append(stack[stack.index(v):] + [v])
      elif v not in state:
        visit(v, stack + [v])
    state[u] = "done"

  for u in sorted(edges):
    if u not in state:
      visit(u, [u])
  assert cycles == [], f"cycles between units: {cycles}"


def _closure(graph, start: str) -> set[str]:
  seen, todo = set(), [start]
  while todo:
    m = todo.pop()
    for t in graph.get(m, ()):
      if t not in seen:
        seen.add(t)
        todo.append(t)
  return seen


def test_the_runtime_reaches_only_formats_agents_and_the_simulator(graph):
  bad = []
  for m in (m for m in graph if unit(m) == "broncho_jax.runtime"):
    for t in graph[m]:
      if unit(t) not in RUNTIME_MAY_IMPORT:
        bad.append(f"{m} imports {t}")
      elif unit(t) == "broncho_jax.sim" and m not in RUNTIME_SIM_MODULES:
        bad.append(f"{m} imports the simulator ({t}); only {sorted(RUNTIME_SIM_MODULES)} may")
    reached = {unit(t) for t in _closure(graph, m)}
    for forbidden in ("broncho_jax.models", "broncho_jax.train", "data_pipeline", "broncho_jax.eval",
                      "broncho_jax.export"):
      if forbidden in reached:
        bad.append(f"{m} reaches {forbidden} through its imports")
  assert bad == [], "\n".join(sorted(set(bad)))


def _external(names: set[str]) -> set[str]:
  return {n.split(".")[0] for n in names if not _internal(n) and n.split(".")[0] not in PACKAGES + ("experiments",)}


def test_configs_import_only_ml_collections_and_rank0_leaves(graph):
  bad = []
  config_files = {m: p for m, p in MODULES.items() if unit(m) == "broncho_jax.configs"}
  config_files.update({f"experiments.{f[:-3]}": os.path.join(REPO, "experiments", f)
                       for f in os.listdir(os.path.join(REPO, "experiments")) if f.endswith(".py")})
  for m, path in sorted(config_files.items()):
    names = imported_names(path, m)
    for t in {_internal(n) for n in names} - {None, "broncho_jax"}:
      if RANKS.get(unit(t)) != 0:
        bad.append(f"{m} imports {t} (rank {RANKS.get(unit(t))})")
    bad += [f"{m} imports {lib}" for lib in sorted(_external(names) - CONFIG_LIBRARIES - {"numpy"})]
  # Rank-0 leaves the configs rely on must themselves stay light (numpy is allowed there, not flax or jax).
  for m in sorted(_closure(graph, "broncho_jax.configs") | {"broncho_jax.configs"}):
    heavy = _external(imported_names(MODULES[m], m)) & {"jax", "flax", "optax", "orbax", "grain",
                                                        "tensorflow_datasets", "cv2"}
    bad += [f"{m} (reached from the configs) imports {h}" for h in sorted(heavy)]
  assert bad == [], "\n".join(bad)


def test_torch_only_in_the_bench_and_the_checkpoint_importer():
  bad = [m for m, p in MODULES.items() if "torch" in _external(imported_names(p, m))
         and not m.startswith(TORCH_ALLOWED)]
  assert bad == [], f"torch imported outside {TORCH_ALLOWED}: {bad}"


def test_the_checker_sees_lazy_and_relative_imports(tmp_path):
  """The rule would be toothless if the parser missed imports inside functions or relative ones."""
  src = tmp_path / "probe.py"
  src.write_text("def f():\n  from broncho_jax.train import loop\n  import broncho_jax.eval.stats\n"
                 "from . import sibling\n")
  names = imported_names(str(src), "broncho_jax.runtime.probe")
  assert {"broncho_jax.train.loop", "broncho_jax.eval.stats", "broncho_jax.runtime.sibling"} <= names
