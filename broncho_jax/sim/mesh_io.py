"""Airway meshes and user centerlines: tree -> watertight mesh, mesh files, and a documented centerline format.

Meshes: `tree_to_mesh` unions one tapered capsule per branch (the convex hull of its two end spheres, which
is exactly the lumen the renderer's SDF traces, less the smooth-min blend) with manifold3d, so the result is
watertight; `export_tree_mesh`/`load_mesh` move it through .ply/.stl/.obj files.

Centerline format "broncho-centerline/1" (a user's CT-derived airway; full text in docs/airway_format.md).
Millimetres, patient frame (+x patient left, +y anterior, +z superior). A graph of centerline samples:

  JSON: {"format": "broncho-centerline/1", "units": "mm",            # units must be "mm" when given
         "species": "human", "tree_id": "patient-7",                  # optional
         "nodes": [{"id": 0, "position": [x, y, z], "radius": r}, ...],   # radius optional (lumen, mm)
         "edges": [{"nodes": [0, 1, 2], "radii": [r0, r1, r2],        # radii optional, per sample
                    "name": "RB1", "lobe": "RUL", "segment": "RB1"}, ...]}   # all three optional
  NPZ (read with allow_pickle=False): format (0-d str), positions (N,3) float, node_ids (N,) int (default
    0..N-1), radii (N,) float with NaN = unknown, edge_offsets (E+1,) int and edge_nodes (M,) int (edge e is
    edge_nodes[edge_offsets[e]:edge_offsets[e+1]]), edge_radii (M,) float, edge_names / edge_lobes /
    edge_segments (E,) str with "" = unknown, species / tree_id (0-d str). Only positions, edge_offsets and
    edge_nodes are required.

An edge is a parent->child polyline of node ids; its parent is the edge that ends at its first node, and
exactly one edge (the trachea) starts at a node no edge ends at. Each edge becomes a chain of straight tapered
branches, one per pair of consecutive samples; generations count bifurcations (an end node with two or more
child edges), not samples, so a polyline split at a degree-2 node keeps its generation. A sample's radius is
the edge's `radii` entry, else its node's radius, else (when a mesh is given) its distance to the mesh surface.
Lobe and segment are inherited by child edges that do not set their own; an edge without a name is named
after its segment when it starts that segment, else "edge<k>"; chain pieces after the first get "#<i>".
"""
from __future__ import annotations

import collections
import heapq
import json
import pathlib

import numpy as np
import trimesh
from manifold3d import Manifold, OpType

from broncho_jax.sim.tree import MAX_COORDINATE_MM, MAX_RADIUS_MM, AirwayTree, Branch

CENTERLINE_FORMAT = "broncho-centerline/1"
MESH_SUFFIXES = (".ply", ".stl", ".obj")


# --- meshes ------------------------------------------------------------------------------------------
def tree_to_mesh(tree: AirwayTree, sections: int = 24) -> trimesh.Trimesh:
  """Watertight union of the branches' tapered capsules; `sections` segments around each sphere."""
  capsules = []
  for b in tree.branches:
    s0 = Manifold.sphere(float(b.radius_start), sections).translate(tuple(float(x) for x in b.start))
    s1 = Manifold.sphere(float(b.radius_end), sections).translate(tuple(float(x) for x in b.end))
    capsules.append(Manifold.batch_hull([s0, s1]))
  # One batched union: manifold3d orders the work itself, much faster than folding pairwise.
  union = Manifold.batch_boolean(capsules, OpType.Add)
  out = union.to_mesh()
  mesh = trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3].astype(np.float64),
                         np.asarray(out.tri_verts, np.int64), process=True)
  if not mesh.is_watertight:  # manifold3d guarantees a manifold; this only guards the conversion
    raise RuntimeError(f"union of {len(tree)} capsules of tree {tree.tree_id} is not watertight")
  return mesh


def export_tree_mesh(tree: AirwayTree, path, sections: int = 24) -> trimesh.Trimesh:
  """Write the tree's lumen mesh to a .ply/.stl/.obj file; returns the mesh."""
  path = pathlib.Path(path)
  if path.suffix.lower() not in MESH_SUFFIXES:
    raise ValueError(f"{path}: unsupported mesh suffix {path.suffix!r}; use one of {MESH_SUFFIXES}")
  mesh = tree_to_mesh(tree, sections)
  path.parent.mkdir(parents=True, exist_ok=True)
  mesh.export(path)
  return mesh


def load_mesh(path, require_watertight: bool = True) -> trimesh.Trimesh:
  """Read a lumen mesh (.ply/.stl/.obj); ValueError if unreadable, empty or (by default) not watertight."""
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"{path}: no such mesh file")
  if path.suffix.lower() not in MESH_SUFFIXES:
    raise ValueError(f"{path}: unsupported mesh suffix {path.suffix!r}; use one of {MESH_SUFFIXES}")
  try:
    mesh = trimesh.load(path, force="mesh", process=True)
  except Exception as e:  # trimesh raises many types for corrupt files; callers want one
    raise ValueError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
  if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
    raise ValueError(f"{path}: file holds no triangles")
  if require_watertight:
    if not mesh.is_watertight:
      mesh.merge_vertices()  # STL stores every triangle's corners apart
    if not mesh.is_watertight:
      open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
      raise ValueError(f"{path}: mesh is not watertight ({open_edges} open edges); the lumen must be a "
                       "closed surface (repair it, e.g. with manifold3d or trimesh.repair)")
    if mesh.volume < 0:  # inside-out winding: flip so `contains` and signed distances mean "in the lumen"
      mesh.invert()
  return mesh


# --- centerline files --------------------------------------------------------------------------------
def _opt_str(x) -> str:
  return "" if x is None else str(x)


def _is_int(value) -> bool:
  # JSON true/false load as Python bools, which are ints; 3.9 is not a node id.
  return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _radius(value, what: str, bad) -> float:
  """A sample's radius: NaN when unknown (None), else a finite number in (0, MAX_RADIUS_MM]."""
  if value is None:
    return np.nan
  if not isinstance(value, (int, float)) or isinstance(value, bool):
    raise bad(f"{what} has a malformed radius {value!r} (a number in mm, or null)")
  try:
    r = float(value)
  except OverflowError:  # an integer too large for a float
    r = np.inf
  if np.isfinite(r) and r <= 0:
    raise bad(f"{what} has a non-positive radius {value!r}")
  if not np.isfinite(r) or r > MAX_RADIUS_MM:
    raise bad(f"{what} has an implausible radius {value!r} (must be finite, in (0, {MAX_RADIUS_MM:g}] mm)")
  return r


def _read_npz(path: pathlib.Path) -> dict:
  """NPZ -> the JSON-shaped dict (pickle-free: object arrays are refused)."""
  with np.load(path, allow_pickle=False) as z:
    keys = set(z.files)
    missing = {"positions", "edge_offsets", "edge_nodes"} - keys
    if missing:
      raise ValueError(f"missing arrays {sorted(missing)}")
    arr = {k: z[k] for k in z.files}
  pos = np.asarray(arr["positions"], np.float64)
  if pos.ndim != 2 or pos.shape[1] != 3:
    raise ValueError(f"positions has shape {pos.shape}, expected (N, 3)")
  n = len(pos)
  ids = arr.get("node_ids", np.arange(n))
  radii = arr.get("radii", np.full(n, np.nan))
  if len(ids) != n or len(radii) != n:
    raise ValueError("node_ids/radii must have one entry per position")
  off, en = np.asarray(arr["edge_offsets"]), np.asarray(arr["edge_nodes"])
  for key, a in (("node_ids", np.asarray(ids)), ("edge_offsets", off), ("edge_nodes", en)):
    if a.dtype.kind not in "iu":  # int() would truncate a float id (3.9 -> 3) into another node
      raise ValueError(f"{key} must be an integer array, got dtype {a.dtype}")
  if off.ndim != 1 or len(off) < 2 or off[0] != 0 or off[-1] != len(en) or np.any(np.diff(off) < 0):
    raise ValueError("edge_offsets must rise from 0 to len(edge_nodes)")
  e_rad = arr.get("edge_radii", np.full(len(en), np.nan))
  if len(e_rad) != len(en):
    raise ValueError("edge_radii must have one entry per edge_nodes entry")
  n_edges = len(off) - 1
  labels = {k: arr.get(f"edge_{k}s", np.full(n_edges, "")) for k in ("name", "lobe", "segment")}
  if any(len(v) != n_edges for v in labels.values()):
    raise ValueError("edge_names/edge_lobes/edge_segments must have one entry per edge")
  nodes = [{"id": int(i), "position": p.tolist(), "radius": None if np.isnan(r) else float(r)}
           for i, p, r in zip(ids, pos, radii)]
  edges = [{"nodes": en[off[e]:off[e + 1]].tolist(),
            "radii": [None if np.isnan(r) else float(r) for r in e_rad[off[e]:off[e + 1]]],
            **{k: str(v[e]) for k, v in labels.items()}} for e in range(n_edges)]
  return {"format": str(arr.get("format", "")), "species": str(arr.get("species", "human")),
          "tree_id": str(arr.get("tree_id", path.stem)), "nodes": nodes, "edges": edges}


def _read(path: pathlib.Path) -> dict:
  if not path.is_file():
    raise FileNotFoundError(f"{path}: no such centerline file")
  try:
    if path.suffix.lower() == ".json":
      with open(path) as f:
        data = json.load(f)
    elif path.suffix.lower() == ".npz":
      data = _read_npz(path)
    else:
      raise ValueError(f"unsupported suffix {path.suffix!r}; use .json or .npz")
  except (OSError, EOFError, KeyError, TypeError, ValueError, RecursionError) as e:  # RecursionError: deep JSON
    raise ValueError(f"{path}: malformed centerline file ({type(e).__name__}: {str(e)[:200]})") from None
  if not isinstance(data, dict) or data.get("format") != CENTERLINE_FORMAT:
    got = data.get("format") if isinstance(data, dict) else type(data).__name__
    raise ValueError(f"{path}: not a centerline file (format={got!r}, expected {CENTERLINE_FORMAT!r})")
  if data.get("units", "mm") != "mm":
    raise ValueError(f"{path}: units must be 'mm', got {data.get('units')!r}")
  return data


def _estimate_radii(mesh, points: np.ndarray) -> np.ndarray:
  """Lumen radius at centerline points = distance to the nearest point of the mesh surface."""
  if not isinstance(mesh, trimesh.Trimesh):
    mesh = load_mesh(mesh, require_watertight=False)
  _, dist, _ = trimesh.proximity.closest_point(mesh, points)
  return np.asarray(dist, np.float64)


def load_centerline(path, mesh=None) -> AirwayTree:
  """Read a "broncho-centerline/1" JSON/NPZ file into an AirwayTree (see the module docstring)."""
  path = pathlib.Path(path)
  data = _read(path)
  try:
    return _to_tree(data, mesh, path)
  except (KeyError, TypeError, IndexError, AttributeError, ValueError) as e:  # structural surprises in JSON
    if isinstance(e, ValueError) and str(e).startswith(f"{path}:"):
      raise  # already says which file and what is wrong
    raise ValueError(f"{path}: malformed centerline file ({type(e).__name__}: {e})") from e


def _to_tree(data: dict, mesh, path: pathlib.Path) -> AirwayTree:
  def bad(msg):
    return ValueError(f"{path}: {msg}")

  nodes, edges = data.get("nodes"), data.get("edges")
  if not isinstance(nodes, list) or not isinstance(edges, list) or not nodes or not edges:
    raise bad("needs non-empty 'nodes' and 'edges' lists")
  index: dict[int, int] = {}
  for k, nd in enumerate(nodes):
    if not isinstance(nd, dict):
      raise bad(f"node {k} must be an object with 'position' (and optional 'id', 'radius'), got {nd!r}")
    nid = nd.get("id", k)
    if not _is_int(nid):
      raise bad(f"node {k}: 'id' must be an integer, got {nid!r}")
    if nid in index:
      raise bad(f"duplicate node id {nid}")
    index[int(nid)] = k
    p = nd.get("position")
    if not isinstance(p, list) or len(p) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                          for v in p):
      raise bad(f"node {k}: every node needs a finite 3-vector 'position' (mm), got {p!r}")
  try:
    pos = np.asarray([nd["position"] for nd in nodes], np.float64)
  except OverflowError:  # an integer too large for a float
    pos = np.full((len(nodes), 3), np.inf)
  if pos.shape != (len(nodes), 3) or not np.all(np.isfinite(pos)):
    raise bad("every node needs a finite 3-vector 'position' (mm)")
  if np.any(np.abs(pos) > MAX_COORDINATE_MM):
    raise bad(f"node {int(np.argmax(np.abs(pos).max(1)))}: 'position' lies beyond +-{MAX_COORDINATE_MM:g} mm")
  node_r = np.asarray([_radius(nd.get("radius"), f"node {k} ('radius')", bad) for k, nd in enumerate(nodes)])

  chains, ends = [], {}
  for e, ed in enumerate(edges):
    if not isinstance(ed, dict):
      raise bad(f"edge {e} must be an object with a 'nodes' list, got {ed!r}")
    ids = ed.get("nodes")
    if not isinstance(ids, list) or len(ids) < 2:
      raise bad(f"edge {e} needs a 'nodes' list of at least 2 node ids")
    if not all(_is_int(i) for i in ids):
      raise bad(f"edge {e}: 'nodes' must be integer node ids, got {[i for i in ids if not _is_int(i)][:5]}")
    unknown = [i for i in ids if i not in index]
    if unknown:
      raise bad(f"edge {e} refers to unknown node ids {unknown[:5]}")
    idx = [index[int(i)] for i in ids]
    r = ed.get("radii")
    if r is None:
      r = [None] * len(idx)
    if not isinstance(r, list):
      raise bad(f"edge {e}: 'radii' must be a list (one per node, null entries allowed), got {r!r}")
    if len(r) != len(idx):
      raise bad(f"edge {e} has {len(r)} radii for {len(idx)} nodes")
    rad = np.asarray([node_r[i] if x is None else _radius(x, f"edge {e} ('radii')", bad) for i, x in zip(idx, r)])
    for key in ("name", "lobe", "segment"):
      if ed.get(key) is not None and not isinstance(ed[key], str):
        raise bad(f"edge {e}: {key!r} must be a string, got {ed[key]!r}")
    if idx[-1] in ends:
      raise bad(f"node {ids[-1]} ends both edge {ends[idx[-1]]} and edge {e} (a merge or cycle, not a tree)")
    ends[idx[-1]] = e
    chains.append((idx, rad))

  parent = [ends.get(idx[0], -1) for idx, _ in chains]
  roots = [e for e, p in enumerate(parent) if p < 0]
  if len(roots) != 1:
    raise bad(f"needs exactly one root edge (the trachea) starting where no edge ends; found {len(roots)}")
  kids = collections.defaultdict(list)
  for e, p in enumerate(parent):
    if p >= 0:
      kids[p].append(e)
  # Parents before children, otherwise in file order (a file written parents-first round-trips its ids).
  order, ready = [], list(roots)
  while ready:
    e = heapq.heappop(ready)
    order.append(e)
    for k in kids[e]:
      heapq.heappush(ready, k)
  if len(order) != len(edges):
    raise bad(f"{len(edges) - len(order)} edges are not connected to the root edge (a cycle?)")

  missing = [(e, k) for e, (_, rad) in enumerate(chains) for k in range(len(rad)) if np.isnan(rad[k])]
  if missing:
    if mesh is None:
      raise bad(f"{len(missing)} centerline samples have no radius and no mesh was given to estimate them")
    est = _estimate_radii(mesh, np.stack([pos[chains[e][0][k]] for e, k in missing]))
    for (e, k), r in zip(missing, est):
      chains[e][1][k] = max(float(r), 1e-3)

  branches: list[Branch] = []
  last_piece, gen, info = {}, {}, {}
  for e in order:
    ed, (idx, rad), p = edges[e], chains[e], parent[e]
    gen[e] = 0 if p < 0 else gen[p] + (1 if len(kids[p]) > 1 else 0)
    p_lobe, p_seg = info[p][1:] if p >= 0 else ("", "")
    lobe = _opt_str(ed.get("lobe")) or p_lobe
    seg = _opt_str(ed.get("segment")) or p_seg
    name = _opt_str(ed.get("name")) or (seg if seg and seg != p_seg else ("trachea" if p < 0 else f"edge{e}"))
    info[e] = (name, lobe, seg)
    pts = pos[idx]
    keep = [0] + [k for k in range(1, len(idx)) if np.linalg.norm(pts[k] - pts[k - 1]) > 1e-6]
    if len(keep) < 2:
      raise bad(f"edge {e} has zero length")
    prev = last_piece.get(p, -1)
    for piece, (a, b) in enumerate(zip(keep[:-1], keep[1:])):
      bid = len(branches)
      branches.append(Branch(id=bid, parent=prev, generation=gen[e], start=pts[a].copy(), end=pts[b].copy(),
                             radius_start=float(rad[a]), radius_end=float(rad[b]),
                             name=name if piece == 0 else f"{name}#{piece}", lobe=lobe, segment=seg))
      prev = bid
    last_piece[e] = prev
  for key in ("species", "tree_id"):
    if data.get(key) is not None and not isinstance(data[key], str):
      raise bad(f"{key!r} must be a string, got {data[key]!r}")
  try:  # the tree's own checks: plausible lengths and coordinates
    tree = AirwayTree(branches, species=str(data.get("species", "human")), seed=0,
                      tree_id=str(data.get("tree_id") or path.stem))
  except ValueError as e:
    raise bad(str(e)) from None
  tree.link_children()
  return tree


def tree_to_centerline(tree: AirwayTree, samples_per_branch: int = 1) -> dict:
  """The tree as a "broncho-centerline/1" dict: one edge per branch, `samples_per_branch` pieces each."""
  nodes = [{"id": 0, "position": [float(x) for x in tree.root.start], "radius": float(tree.root.radius_start)}]
  end_node, edges = {}, []
  for b in tree.branches:
    first = end_node[b.parent] if b.parent >= 0 else 0
    if np.linalg.norm(np.asarray(nodes[first]["position"]) - b.start) > 1e-6:
      raise ValueError(f"branch {b.name} does not start at its parent's end; not a centerline graph")
    ids, radii = [first], [float(b.radius_start)]
    for k in range(1, samples_per_branch + 1):
      u = k / samples_per_branch
      r = float(b.radius_start * (1 - u) + b.radius_end * u)
      nodes.append({"id": len(nodes), "position": [float(x) for x in b.start * (1 - u) + b.end * u],
                    "radius": r})
      ids.append(len(nodes) - 1)
      radii.append(r)
    end_node[b.id] = ids[-1]
    edges.append({"nodes": ids, "radii": radii, "name": b.name, "lobe": b.lobe, "segment": b.segment})
  return {"format": CENTERLINE_FORMAT, "units": "mm", "species": tree.species, "tree_id": tree.tree_id,
          "nodes": nodes, "edges": edges}


def save_centerline(data: dict, path) -> None:
  """Write a centerline dict (e.g. from `tree_to_centerline`) as .json or .npz."""
  path = pathlib.Path(path)
  if path.suffix.lower() == ".json":
    with open(path, "w") as f:
      json.dump(data, f)
    return
  if path.suffix.lower() != ".npz":
    raise ValueError(f"{path}: unsupported suffix {path.suffix!r}; use .json or .npz")
  nan = lambda x: np.nan if x is None else float(x)  # noqa: E731
  edges = data["edges"]
  seqs = [e["nodes"] for e in edges]
  np.savez(path, format=np.array(data["format"]), species=np.array(data.get("species", "human")),
           tree_id=np.array(data.get("tree_id", path.stem)),
           positions=np.asarray([n["position"] for n in data["nodes"]], np.float64),
           node_ids=np.asarray([n["id"] for n in data["nodes"]], np.int64),
           radii=np.asarray([nan(n.get("radius")) for n in data["nodes"]], np.float64),
           edge_offsets=np.concatenate([[0], np.cumsum([len(s) for s in seqs])]).astype(np.int64),
           edge_nodes=np.concatenate(seqs).astype(np.int64),
           edge_radii=np.asarray([nan(r) for e in edges for r in (e.get("radii") or [None] * len(e["nodes"]))]),
           **{f"edge_{k}s": np.asarray([_opt_str(e.get(k)) for e in edges], dtype=str)
              for k in ("name", "lobe", "segment")})
