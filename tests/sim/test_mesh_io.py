"""Tree meshes (watertight union, file round trips) and the user centerline format (JSON/NPZ)."""
import json

import numpy as np
import pytest
import trimesh

from broncho_jax.sim import airway_gen as ag
from broncho_jax.sim import mesh_io as mi
from broncho_jax.sim.tree import AirwayTree, Branch


@pytest.fixture(scope="module")
def small():
  """Trachea, main and lobar bronchi of the canonical phantom template: 7 capsules, meshes in milliseconds."""
  return ag.truncate_tree(ag.make_human_tree(0, max_depth=0), 2)


@pytest.fixture(scope="module")
def small_mesh(small):
  return mi.tree_to_mesh(small, sections=16)


def _inside_capsules(tree, pts):
  """Analytic point-in-lumen test (distance to axis < interpolated radius), independent of any mesh."""
  inside = np.zeros(len(pts), bool)
  for b in tree.branches:
    ab = b.end - b.start
    u = np.clip((pts - b.start) @ ab / (ab @ ab), 0, 1)
    d = np.linalg.norm(pts - b.start - u[:, None] * ab, axis=1)
    inside |= d <= b.radius_start + u * (b.radius_end - b.radius_start)
  return inside


# --- meshes ------------------------------------------------------------------------------------------
def test_single_capsule_matches_trimesh_capsule():
  tube = AirwayTree([Branch(0, -1, 0, np.zeros(3), np.array([0.0, 0.0, -20.0]), 3.0, 3.0, "trachea")])
  m = mi.tree_to_mesh(tube, sections=24)
  ref = trimesh.creation.capsule(height=20.0, radius=3.0, count=[24, 24])
  assert m.is_watertight
  assert m.volume == pytest.approx(ref.volume, rel=0.01)
  assert m.volume == pytest.approx(np.pi * 9 * 20 + 4 / 3 * np.pi * 27, rel=0.03)  # polygons sit inside


def test_union_is_watertight_and_has_the_lumen_volume(small, small_mesh):
  assert small_mesh.is_watertight and small_mesh.is_winding_consistent and small_mesh.volume > 0
  rng = np.random.default_rng(0)
  lo, hi = small_mesh.bounds
  pts = rng.uniform(lo, hi, size=(60_000, 3))
  inside = _inside_capsules(small, pts)
  mc_volume = inside.mean() * np.prod(hi - lo)
  assert small_mesh.volume == pytest.approx(mc_volume, rel=0.04)
  # trimesh's own ray-based containment agrees with the analytic lumen almost everywhere.
  sub = pts[:3000]
  assert (small_mesh.contains(sub) == inside[:3000]).mean() > 0.97


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".obj"])
def test_mesh_file_round_trip(small, small_mesh, tmp_path, suffix):
  path = tmp_path / f"airway{suffix}"
  mi.export_tree_mesh(small, path, sections=16)
  loaded = mi.load_mesh(path)
  assert loaded.is_watertight
  assert loaded.volume == pytest.approx(small_mesh.volume, rel=1e-4)
  mids = np.stack([(b.start + b.end) / 2 for b in small.branches])
  assert loaded.contains(mids).all()


def test_load_mesh_errors(tmp_path):
  with pytest.raises(FileNotFoundError):
    mi.load_mesh(tmp_path / "absent.stl")
  junk = tmp_path / "junk.ply"
  junk.write_text("this is not a mesh")
  with pytest.raises(ValueError, match="junk.ply"):
    mi.load_mesh(junk)
  with pytest.raises(ValueError, match="suffix"):
    mi.load_mesh(junk.rename(tmp_path / "junk.xyz"))
  empty = tmp_path / "empty.stl"
  empty.write_text("")
  with pytest.raises(ValueError, match="empty.stl"):
    mi.load_mesh(empty)
  box = trimesh.creation.box()
  open_box = trimesh.Trimesh(box.vertices, box.faces[:-1])  # one triangle missing: a hole
  open_box.export(tmp_path / "open.stl")
  with pytest.raises(ValueError, match="not watertight"):
    mi.load_mesh(tmp_path / "open.stl")
  assert len(mi.load_mesh(tmp_path / "open.stl", require_watertight=False).faces) == 11
  with pytest.raises(ValueError, match="suffix"):
    mi.export_tree_mesh(ag.truncate_tree(ag.make_human_tree(0, max_depth=0), 0), tmp_path / "a.vtk")


# --- centerlines -------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_centerline_round_trip_is_exact(tmp_path, suffix):
  tree = ag.make_human_tree(0, max_depth=2)
  path = tmp_path / f"cl{suffix}"
  mi.save_centerline(mi.tree_to_centerline(tree), path)
  back = mi.load_centerline(path)
  assert len(back) == len(tree)
  for a, b in zip(tree.branches, back.branches):
    assert (a.parent, a.generation, a.name, a.lobe, a.segment) == (b.parent, b.generation, b.name, b.lobe, b.segment)
    np.testing.assert_allclose([*a.start, *a.end, a.radius_start, a.radius_end],
                               [*b.start, *b.end, b.radius_start, b.radius_end], atol=1e-9)
  assert ag.plan_target_branches(back) == ag.plan_target_branches(tree)


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_polyline_edges_become_chains(tmp_path, suffix):
  tree = ag.make_human_tree(0, max_depth=1)
  path = tmp_path / f"cl{suffix}"
  mi.save_centerline(mi.tree_to_centerline(tree, samples_per_branch=3), path)
  back = mi.load_centerline(path)
  assert len(back) == 3 * len(tree)
  firsts = [b for b in back.branches if "#" not in b.name]
  assert [b.name for b in firsts] == [b.name for b in tree.branches]
  for a, b in zip(tree.branches, firsts):
    assert b.generation == a.generation  # generations count bifurcations, not samples
    chain = [b] + [back.branches[b.id + k] for k in (1, 2)]
    assert [c.name for c in chain[1:]] == [f"{a.name}#1", f"{a.name}#2"]
    assert all(c.generation == a.generation for c in chain)
    np.testing.assert_allclose(chain[-1].end, a.end, atol=1e-9)
    np.testing.assert_allclose(chain[0].start, a.start, atol=1e-9)
  assert back.by_name("RB1").segment == "RB1" and sorted(back.segment_names()) == sorted(ag.BOYDEN_SEGMENTS)


def _y_file(path, **edge_overrides):
  """A trachea split at a degree-2 node (two edges), then a bifurcation; radii on nodes."""
  nodes = [{"id": 10 + i, "position": p, "radius": r} for i, (p, r) in enumerate([
      ([0, 0, 0], 9.0), ([0, 0, -50], 8.8), ([0, 0, -100], 8.5), ([-10, 0, -120], 7.0), ([20, 0, -130], 6.0)])]
  edges = [{"nodes": [10, 11]}, {"nodes": [11, 12]},
           {"nodes": [12, 13], "lobe": "RUL", "segment": "RB1"}, {"nodes": [12, 14], "name": "left"}]
  data = {"format": mi.CENTERLINE_FORMAT, "units": "mm", "nodes": nodes, "edges": edges, **edge_overrides}
  path.write_text(json.dumps(data))
  return path


def test_hand_written_centerline(tmp_path):
  t = mi.load_centerline(_y_file(tmp_path / "y.json"))
  assert [b.name for b in t.branches] == ["trachea", "edge1", "RB1", "left"]
  assert [b.generation for b in t.branches] == [0, 0, 1, 1]
  assert [b.parent for b in t.branches] == [-1, 0, 1, 1]
  assert (t.by_name("RB1").lobe, t.by_name("RB1").segment, t.by_name("left").segment) == ("RUL", "RB1", "")
  assert t.branches[1].radius_start == 8.8 and t.branches[3].radius_end == 6.0
  assert t.tree_id == "y"


def test_radii_estimated_from_the_mesh(tmp_path, small):
  data = mi.tree_to_centerline(small, samples_per_branch=2)
  for n in data["nodes"]:
    n.pop("radius")
  for e in data["edges"]:
    e.pop("radii")
  mi.save_centerline(data, tmp_path / "bare.json")
  with pytest.raises(ValueError, match="no radius"):
    mi.load_centerline(tmp_path / "bare.json")
  fine = mi.tree_to_mesh(small, sections=32)  # facets sit inside the sphere: fine ones for a 4% check
  fine.export(tmp_path / "lumen.ply")
  for mesh in (fine, tmp_path / "lumen.ply"):
    est = mi.load_centerline(tmp_path / "bare.json", mesh=mesh)
    for name in ("trachea", "LMB", "RMB"):
      b, half = small.by_name(name), est.by_name(name)
      # The sample in the middle of the branch is far from other lumens: distance to wall = lumen radius.
      assert half.radius_end == pytest.approx((b.radius_start + b.radius_end) / 2, rel=0.04)
    # The union only adds lumen, so the wall is never nearer than the branch's own radius (less facets).
    assert all(e.radius_start >= 0.97 * small.branches[i // 2].radius_start
               for i, e in enumerate(est.branches) if i % 2 == 0 and i > 0)


MALFORMED = {
    "format": ({"format": "something-else"}, "not a centerline"),
    "units": ({"units": "cm"}, "units"),
    "unknown node": ({"edges": [{"nodes": [10, 99]}]}, "unknown node"),
    "short edge": ({"edges": [{"nodes": [10]}]}, "at least 2"),
    "two roots": ({"edges": [{"nodes": [10, 11]}, {"nodes": [12, 13]}]}, "exactly one root"),
    "merge": ({"edges": [{"nodes": [10, 11]}, {"nodes": [11, 12]}, {"nodes": [10, 12]}]}, "merge or cycle"),
    "cycle": ({"edges": [{"nodes": [10, 11]}, {"nodes": [12, 13]}, {"nodes": [13, 12]}]}, "not connected"),
    "radius": ({"edges": [{"nodes": [10, 11], "radii": [1.0, -2.0]}]}, "non-positive"),
    "no nodes": ({"nodes": []}, "non-empty"),
    "position": ({"nodes": [{"id": 0, "position": [0, 1]}]}, "position"),
    "missing position": ({"nodes": [{"id": 10}]}, "'position'"),
    "text radius": ({"edges": [{"nodes": [10, 11], "radii": ["wide", 2.0]}]}, "malformed"),
    # Hostile values that used to escape as AttributeError, or be coerced (3.9 -> node 3, true -> 1.0 mm) or
    # accepted (an infinite lumen) and reach the renderer.
    "nodes not objects": ({"nodes": [1, 2, 3]}, "node 0 must be an object"),
    "fractional node id": ({"nodes": [{"id": 0, "position": [0, 0, 0], "radius": 5.0},
                                      {"id": 3.9, "position": [0, 0, -50], "radius": 5.0}],
                            "edges": [{"nodes": [0, 3]}]}, r"node 1: 'id' must be an integer, got 3\.9"),
    "fractional edge node": ({"edges": [{"nodes": [10.9, 11]}]}, "'nodes' must be integer node ids"),
    "infinite radius": ({"edges": [{"nodes": [10, 11], "radii": [float("inf"), 2.0]}]}, "implausible radius inf"),
    "huge radius": ({"edges": [{"nodes": [10, 11], "radii": [1e300, 2.0]}]}, "implausible radius 1e\\+300"),
    "wide radius": ({"edges": [{"nodes": [10, 11], "radii": [51.0, 2.0]}]}, r"implausible radius 51\.0"),
    "bool radius": ({"edges": [{"nodes": [10, 11], "radii": [True, 2.0]}]}, "malformed radius True"),
    "radii not a list": ({"edges": [{"nodes": [10, 11], "radii": 5}]}, "'radii' must be a list"),
    "edges not objects": ({"edges": [[10, 11]]}, "edge 0 must be an object"),
    "far node": ({"nodes": [{"id": 0, "position": [0, 0, 0], "radius": 5.0},
                            {"id": 1, "position": [0, 0, -1000], "radius": 5.0}], "edges": [{"nodes": [0, 1]}]},
                 r"length 1000 mm is outside \(0, 400\] mm"),
    "numeric name": ({"edges": [{"nodes": [10, 11], "name": 7}]}, "'name' must be a string"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_json_is_rejected_with_the_file_name(tmp_path, case):
  overrides, msg = MALFORMED[case]
  path = _y_file(tmp_path / "bad.json", **overrides)
  with pytest.raises(ValueError, match=msg) as err:
    mi.load_centerline(path)
  assert "bad.json" in str(err.value)


def test_malformed_files(tmp_path):
  with pytest.raises(FileNotFoundError):
    mi.load_centerline(tmp_path / "absent.json")
  (tmp_path / "broken.json").write_text("{not json")
  with pytest.raises(ValueError, match="broken.json"):
    mi.load_centerline(tmp_path / "broken.json")
  (tmp_path / "junk.npz").write_bytes(b"PK-not-a-zip")
  with pytest.raises(ValueError, match="junk.npz"):
    mi.load_centerline(tmp_path / "junk.npz")
  np.savez(tmp_path / "partial.npz", format=np.array(mi.CENTERLINE_FORMAT), positions=np.zeros((2, 3)))
  with pytest.raises(ValueError, match="missing arrays"):
    mi.load_centerline(tmp_path / "partial.npz")
  # Object arrays need pickle: refused, never unpickled.
  np.savez(tmp_path / "pickled.npz", format=np.array(mi.CENTERLINE_FORMAT), positions=np.zeros((2, 3)),
           edge_offsets=np.array([0, 2]), edge_nodes=np.array([0, 1]), edge_names=np.array([{"x": 1}], object))
  with pytest.raises(ValueError, match="pickled.npz"):
    mi.load_centerline(tmp_path / "pickled.npz")
  with pytest.raises(ValueError, match="suffix"):
    (tmp_path / "a.txt").write_text("{}")
    mi.load_centerline(tmp_path / "a.txt")


def test_deeply_nested_json_is_a_value_error(tmp_path):
  """Nesting past the recursion limit used to escape as RecursionError from both tree readers."""
  for name, load in (("deep_cl.json", mi.load_centerline), ("deep_tree.json", AirwayTree.load_json)):
    (tmp_path / name).write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=f"{name}: malformed .*RecursionError"):
      load(tmp_path / name)


# --- the airway tree file (AirwayTree.save_json / load_json) ----------------------------------------------
def _tree_file(path, edit):
  data = ag.truncate_tree(ag.make_human_tree(0, max_depth=0), 2).to_dict()
  edit(data)
  path.write_text(json.dumps(data))
  return path


def _set(index: int, **fields):
  return lambda d: d["branches"][index].update(fields)


TREE_MALFORMED = {
    "not an object": (lambda d: d.clear() or d.update(x=1), "not an airway tree file"),
    "top-level list": (None, "not an airway tree file"),
    "branches not objects": (lambda d: d.update(branches=[1, 2, 3]), "branch 0: must be a JSON object"),
    "fractional id": (_set(2, id=2.9), r"branch 2: 'id' must be an integer, got 2\.9"),
    "bool parent": (_set(2, parent=True), "branch 2: 'parent' must be an integer, got True"),
    "infinite radius": (_set(2, radius_start=float("inf")), r"branch 2: 'radius_start' must be a finite radius"),
    "huge radius": (_set(2, radius_end=1e300), r"branch 2: 'radius_end' must be a finite radius"),
    "negative radius": (_set(2, radius_end=-1.0), r"branch 2: 'radius_end' must be a finite radius"),
    "NaN start": (_set(2, start=[float("nan"), 0.0, 0.0]), "branch 2: 'start' must be 3 finite numbers"),
    "missing radius": (lambda d: d["branches"][1].pop("radius_end"), r"branch 1: missing \['radius_end'\]"),
    "parent after child": (_set(2, parent=5), "branch 2 .* has parent 5 not before it"),
    "unknown root parent": (_set(0, parent=-7), "branch 0 .* has parent -7"),
    "long branch": (_set(2, end=[0.0, 0.0, -5000.0]), r"branch 2 .*: length .* mm is outside \(0, 400\] mm"),
    "text seed": (lambda d: d.update(seed="x"), "'seed' must be an integer"),
    "huge int": (None, "malformed airway tree JSON"),
}


@pytest.mark.parametrize("case", sorted(TREE_MALFORMED))
def test_malformed_tree_file_names_the_file_and_field(tmp_path, case):
  edit, msg = TREE_MALFORMED[case]
  path = tmp_path / "tree.json"
  if case == "top-level list":
    path.write_text("[1, 2, 3]")
  elif case == "huge int":
    path.write_text('{"format": "broncho-airway-tree/1", "seed": ' + "9" * 5000 + "}")
  else:
    _tree_file(path, edit)
  with pytest.raises(ValueError, match=msg) as err:
    AirwayTree.load_json(path)
  assert str(err.value).startswith(str(path))


def test_tree_file_round_trip(tmp_path):
  tree = ag.make_human_tree(0, max_depth=1)
  tree.save_json(tmp_path / "tree.json")
  back = AirwayTree.load_json(tmp_path / "tree.json")
  assert back.to_dict() == tree.to_dict() and [b.children for b in back.branches] == [b.children for b in tree.branches]
