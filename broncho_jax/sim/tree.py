"""The airway tree every part of the simulator shares: branches as tapered tubes along a centerline.

A branch is a straight tapered tube from `start` to `end` (millimetres, patient frame: +x patient left,
+y anterior, +z superior; the trachea runs down -z). Its lumen is the tapered capsule of radii
`radius_start` -> `radius_end`. Procedural trees (`airway_gen`), imported CT centerlines (`mesh_io`) and the
renderer all speak this structure; the renderer reads it as flat arrays (`capsule_arrays`).
"""
from __future__ import annotations

import dataclasses
import json
from typing import Sequence

import numpy as np

# Plausibility bounds for any tree, procedural or imported. A lumen wider than this (a human trachea is ~9 mm
# in radius, a pig's less) or a straight branch longer than a whole airway is a unit or data error, and would
# otherwise reach the renderer and planner as a huge or infinite capsule.
MAX_RADIUS_MM = 50.0
MAX_BRANCH_LENGTH_MM = 400.0
MAX_COORDINATE_MM = 10_000.0   # |x|, |y|, |z|: keeps every position far inside float32's range
MAX_GENERATION = 64            # human airways branch ~23 times
TREE_FORMAT = "broncho-airway-tree/1"


def _is_int(value) -> bool:
  # JSON true/false load as Python bools, which are ints; 3.9 is not an id.
  return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
  return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value) -> bool:
  try:
    return bool(np.isfinite(float(value)))
  except OverflowError:  # an integer too large for a float
    return False


@dataclasses.dataclass
class Branch:
  id: int
  parent: int                      # -1 for the root (trachea)
  generation: int                  # trachea = 0
  start: np.ndarray                # (3,) mm
  end: np.ndarray                  # (3,) mm
  radius_start: float              # mm
  radius_end: float                # mm
  name: str                        # anatomical name: "trachea", "RMB", "RB1", "RB1.1.2", ...
  lobe: str = ""                   # "RUL", "RML", "RLL", "LUL", "LLL"; "" above the lobes
  segment: str = ""                # Boyden segment this branch is, or lies in ("" above segments)
  children: list[int] = dataclasses.field(default_factory=list)

  @property
  def length(self) -> float:
    return float(np.linalg.norm(np.asarray(self.end) - np.asarray(self.start)))

  @property
  def direction(self) -> np.ndarray:
    d = np.asarray(self.end, np.float64) - np.asarray(self.start, np.float64)
    return d / max(np.linalg.norm(d), 1e-9)

  @property
  def min_diameter(self) -> float:
    return 2.0 * min(self.radius_start, self.radius_end)


@dataclasses.dataclass
class AirwayTree:
  branches: list[Branch]
  species: str = "human"           # "human" | "porcine"
  seed: int = 0
  tree_id: str = "tree"

  def __post_init__(self):
    self._check()

  # --- structure -------------------------------------------------------------------------------------
  def _check(self):
    for i, b in enumerate(self.branches):
      if b.id != i:
        raise ValueError(f"branch ids must equal their index; branch {i} has id {b.id}")
      if b.parent >= i:
        raise ValueError(f"branch {i} ({b.name}) has parent {b.parent} not before it (parents come first)")
      if b.parent < 0 and i != 0:
        raise ValueError(f"only branch 0 may be the root; branch {i} ({b.name}) has no parent")
      if b.parent < -1:
        raise ValueError(f"branch {i} ({b.name}) has parent {b.parent}: parents are branch ids, or -1 for the root")
      if b.radius_start <= 0 or b.radius_end <= 0:
        raise ValueError(f"branch {i} ({b.name}) has a non-positive radius")
      for key in ("radius_start", "radius_end"):
        r = getattr(b, key)
        if not _finite(r) or not 0 < r <= MAX_RADIUS_MM:
          raise ValueError(f"branch {i} ({b.name}): {key} {r!r} mm is outside (0, {MAX_RADIUS_MM:g}] mm")
      for key in ("start", "end"):
        p = np.asarray(getattr(b, key), np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or np.any(np.abs(p) > MAX_COORDINATE_MM):
          raise ValueError(f"branch {i} ({b.name}): {key} must be 3 finite coordinates within "
                           f"+-{MAX_COORDINATE_MM:g} mm, got {getattr(b, key)!r}")
      if not 0 < b.length <= MAX_BRANCH_LENGTH_MM:
        raise ValueError(f"branch {i} ({b.name}): length {b.length:g} mm is outside (0, {MAX_BRANCH_LENGTH_MM:g}] mm")

  @property
  def root(self) -> Branch:
    return self.branches[0]

  def __len__(self) -> int:
    return len(self.branches)

  def by_name(self, name: str) -> Branch:
    for b in self.branches:
      if b.name == name:
        return b
    raise KeyError(f"no branch named {name!r} in tree {self.tree_id}; segments: {self.segment_names()}")

  def segment_names(self) -> list[str]:
    """Names of branches that are a Boyden segmental bronchus (their `segment` equals their `name`)."""
    return [b.name for b in self.branches if b.segment and b.segment == b.name]

  def leaves(self) -> list[Branch]:
    return [b for b in self.branches if not b.children]

  def path_to(self, branch_id: int) -> list[int]:
    """Branch ids from the trachea down to `branch_id`, inclusive."""
    path = []
    i = int(branch_id)
    while i >= 0:
      path.append(i)
      i = self.branches[i].parent
    return path[::-1]

  def max_generation(self) -> int:
    return max(b.generation for b in self.branches)

  # --- geometry --------------------------------------------------------------------------------------
  def capsule_arrays(self) -> dict[str, np.ndarray]:
    """Flat float32 arrays for the renderer/kinematics: p0, p1 (N,3), r0, r1 (N,)."""
    return {
        "p0": np.stack([np.asarray(b.start, np.float32) for b in self.branches]),
        "p1": np.stack([np.asarray(b.end, np.float32) for b in self.branches]),
        "r0": np.asarray([b.radius_start for b in self.branches], np.float32),
        "r1": np.asarray([b.radius_end for b in self.branches], np.float32),
    }

  def centerline(self, path: Sequence[int], spacing_mm: float = 0.5) -> dict[str, np.ndarray]:
    """Centerline polyline along a branch path, resampled every `spacing_mm`.

    Returns points (M,3), radius (M,), branch id (M,), generation (M,) and arc length s (M,) in mm.
    """
    pts, rad, bid = [], [], []
    for k, i in enumerate(path):
      b = self.branches[i]
      if k > 0 and b.parent != path[k - 1]:
        raise ValueError(f"path is not connected: {self.branches[path[k - 1]].name} -> {b.name}")
      n = max(2, int(np.ceil(b.length / spacing_mm)) + 1)
      u = np.linspace(0.0, 1.0, n)[(1 if k > 0 else 0):]
      pts.append(np.asarray(b.start)[None] * (1 - u[:, None]) + np.asarray(b.end)[None] * u[:, None])
      rad.append(b.radius_start * (1 - u) + b.radius_end * u)
      bid.append(np.full(len(u), i))
    points = np.concatenate(pts).astype(np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    branch_ids = np.concatenate(bid).astype(np.int32)
    gens = np.asarray([self.branches[i].generation for i in branch_ids], np.int32)
    return {"points": points, "radius": np.concatenate(rad), "branch": branch_ids, "generation": gens, "s": s}

  # --- serialisation (a documented, pickle-free format) ---------------------------------------------
  def to_dict(self) -> dict:
    return {
        "format": TREE_FORMAT,
        "species": self.species, "seed": int(self.seed), "tree_id": self.tree_id,
        "branches": [
            {"id": b.id, "parent": b.parent, "generation": b.generation, "name": b.name, "lobe": b.lobe,
             "segment": b.segment, "start": [float(x) for x in b.start], "end": [float(x) for x in b.end],
             "radius_start": float(b.radius_start), "radius_end": float(b.radius_end)}
            for b in self.branches
        ],
    }

  @classmethod
  def from_dict(cls, d: dict, where: str = "airway tree") -> "AirwayTree":
    """The tree of a `to_dict` dict, checked strictly: every problem is a ValueError naming `where` (the file)
    and the branch and field."""
    if not isinstance(d, dict) or d.get("format") != TREE_FORMAT:
      got = d.get("format") if isinstance(d, dict) else type(d).__name__
      raise ValueError(f"{where}: not an airway tree file (format={got!r}, expected {TREE_FORMAT!r})")
    raw = d.get("branches")
    if not isinstance(raw, list) or not raw:
      raise ValueError(f"{where}: 'branches' must be a non-empty list")
    for key, ok, what in (("species", lambda v: isinstance(v, str), "a string"),
                          ("seed", lambda v: _is_int(v) and 0 <= v < 2**31, "an integer in [0, 2**31)"),
                          ("tree_id", lambda v: isinstance(v, str), "a string")):
      if key in d and not ok(d[key]):
        raise ValueError(f"{where}: {key!r} must be {what}, got {d[key]!r}")
    branches = []
    for k, e in enumerate(raw):
      at = f"{where}: branch {k}"
      if not isinstance(e, dict):
        raise ValueError(f"{at}: must be a JSON object, got {type(e).__name__}")
      missing = [key for key in ("id", "parent", "generation", "name", "start", "end", "radius_start", "radius_end")
                 if key not in e]
      if missing:
        raise ValueError(f"{at}: missing {missing}")
      for key in ("id", "parent", "generation"):
        if not _is_int(e[key]):
          raise ValueError(f"{at}: {key!r} must be an integer, got {e[key]!r}")
      if not 0 <= e["generation"] <= MAX_GENERATION:
        raise ValueError(f"{at}: 'generation' must be in [0, {MAX_GENERATION}], got {e['generation']}")
      for key in ("start", "end"):
        if not isinstance(e[key], list) or len(e[key]) != 3 or not all(_is_number(v) and _finite(v) for v in e[key]):
          raise ValueError(f"{at}: {key!r} must be 3 finite numbers (mm), got {e[key]!r}")
      for key in ("radius_start", "radius_end"):
        r = e[key]
        if not _is_number(r) or not _finite(r) or not 0 < r <= MAX_RADIUS_MM:
          raise ValueError(f"{at}: {key!r} must be a finite radius in (0, {MAX_RADIUS_MM:g}] mm, got {r!r}")
      for key in ("name", "lobe", "segment"):
        if not isinstance(e.get(key, ""), str):
          raise ValueError(f"{at}: {key!r} must be a string, got {e[key]!r}")
      branches.append(Branch(
          id=e["id"], parent=e["parent"], generation=e["generation"],
          start=np.asarray(e["start"], np.float64), end=np.asarray(e["end"], np.float64),
          radius_start=float(e["radius_start"]), radius_end=float(e["radius_end"]),
          name=e["name"], lobe=e.get("lobe", ""), segment=e.get("segment", "")))
    try:  # ids, parents (existing, before their children: no cycles), lengths and coordinates
      tree = cls(branches, species=d.get("species", "human"), seed=d.get("seed", 0), tree_id=d.get("tree_id", "tree"))
    except ValueError as e:
      raise ValueError(f"{where}: {e}") from None
    tree.link_children()
    return tree

  def link_children(self) -> None:
    for b in self.branches:
      b.children = []
    for b in self.branches:
      if b.parent >= 0:
        self.branches[b.parent].children.append(b.id)

  def save_json(self, path) -> None:
    with open(path, "w") as f:
      json.dump(self.to_dict(), f)

  @classmethod
  def load_json(cls, path) -> "AirwayTree":
    with open(path, "rb") as f:
      text = f.read()
    try:  # ValueError covers bad UTF-8 and integers past Python's digit limit; RecursionError deep nesting
      d = json.loads(text)
    except (ValueError, RecursionError) as e:
      raise ValueError(f"{path}: malformed airway tree JSON ({type(e).__name__}: {str(e)[:200]})") from None
    return cls.from_dict(d, where=str(path))
