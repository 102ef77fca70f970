"""Procedural airway trees: an anatomical template for the first generations, Kitaoka subtrees below.

A free Kitaoka-style tree shrinks too slowly near the top (ANCHORS), so the lobar and Boyden segmental
bronchi come from a hand-written template (human, or porcine with a tracheal bronchus) whose directions,
lengths and diameters get a seeded perturbation scaled by `variation`. Below every segmental bronchus a
dichotomous subtree is grown after Kitaoka et al. 1999: flow ratio r, daughter diameters
d0 r^(1/n) (minor) and d0 (1-r)^(1/n) (major) with n = 2.8, optimal branching angles, length ~3x diameter,
each branching plane turned ~90 deg from the previous one, and a clearance test that keeps new lumens from
running into existing ones.

Generations count real branchings: every branch here is one child of a bifurcation (or trifurcation), so
generation = parent generation + 1; the trachea is 0. Subtree branches are named after their segment:
"RB1.1" is the major (larger) daughter of RB1, "RB1.2" the minor one, "RB1.1.2" the minor daughter of RB1.1.

Seeding: every draw comes from `numpy.random.default_rng([seed, species_salt, ...])`: stream (0, k) for
template entry k and crc32(segment name) for each segment's subtree, so the same seed gives the same tree
bit for bit and one entry's retries or one segment's growth do not shift the draws of the others.
"""
from __future__ import annotations

import collections
import dataclasses
import itertools
import zlib

import numpy as np

from broncho_jax.actions import SCOPE_DIAMETER_MM
from broncho_jax.sim.tree import AirwayTree, Branch
from broncho_jax.constants import HELDOUT_PHANTOM_SEED  # noqa: F401  (re-exported)

KITAOKA_N = 2.8                    # diameter exponent of Kitaoka's flow-diameter law
MAX_BRANCH_ANGLE_DEG = 60.0        # Tawhai's angle limit: no daughter turns back towards its parent
BOYDEN_SEGMENTS = ("RB1", "RB2", "RB3", "RB4", "RB5", "RB6", "RB7", "RB8", "RB9", "RB10",
                   "LB1+2", "LB3", "LB4", "LB5", "LB6", "LB7+8", "LB9", "LB10")
# The paper's phantom had 17 segmental targets but does not say which segment it lacked. We leave out RB7
# (medial basal): the smallest right basal segment, leaving the basal trunk medially at a sharp angle, the
# hardest to label and to enter; LB5, LB10, RB2, RB5 and RB10 (the paper's artifact trials) must stay in.
DEFAULT_PHANTOM_TARGETS: tuple[str, ...] = tuple(s for s in BOYDEN_SEGMENTS if s != "RB7")
DEFAULT_PHANTOM_SEED = 0           # the phantom that training domains are built around
WEIBEL_DIAMETER_MM = {0: 18.0, 1: 12.2, 2: 8.3, 3: 5.6, 4: 4.5, 5: 3.5, 6: 2.8}
_SALT = {"human": 0, "porcine": 1}
_TEMPLATE_TRIES = 5


@dataclasses.dataclass(frozen=True)
class _T:
  """One template branch: direction in the patient frame (+x left, +y anterior, +z superior), mm."""
  name: str
  parent: str
  direction: tuple[float, float, float]
  length: float
  diameter: float
  lobe: str = ""


_HUMAN = (
    _T("trachea", "", (0, 0, -1), 112, 18.5),
    _T("RMB", "trachea", (-0.4226, -0.05, -0.9063), 25, 16.0),          # 25 deg from the tracheal axis
    _T("LMB", "trachea", (0.7071, -0.08, -0.7071), 48, 13.0),            # 45 deg, longer and narrower
    _T("RUL", "RMB", (-0.95, -0.05, 0.3), 12, 10.5, "RUL"),
    _T("BI", "RMB", (-0.2, -0.05, -1), 24, 12.0),                        # bronchus intermedius: above 2 lobes
    _T("RB1", "RUL", (-0.25, 0.05, 1), 12, 6.0, "RUL"),                  # apical: up
    _T("RB2", "RUL", (-0.55, -0.8, 0.3), 12, 6.5, "RUL"),                # posterior
    _T("RB3", "RUL", (-0.55, 0.8, -0.05), 12, 5.5, "RUL"),               # anterior
    _T("RML", "BI", (-0.25, 0.9, -0.3), 12, 7.0, "RML"),
    _T("RLL", "BI", (-0.15, -0.1, -1), 10, 10.5, "RLL"),
    _T("RB4", "RML", (-0.8, 0.55, -0.3), 10, 5.5, "RML"),                # lateral
    _T("RB5", "RML", (0.15, 0.9, -0.4), 10, 5.5, "RML"),                 # medial
    _T("RB6", "RLL", (-0.2, -1.0, 0.15), 10, 6.5, "RLL"),                # superior (posterior)
    _T("RLL.basal", "RLL", (-0.15, 0.0, -1), 12, 9.5, "RLL"),
    _T("RB7", "RLL.basal", (0.7, 0.25, -0.7), 10, 5.0, "RLL"),             # medial basal
    _T("RB8-10", "RLL.basal", (-0.2, -0.05, -1), 10, 9.0, "RLL"),
    _T("RB8", "RB8-10", (-0.35, 0.8, -0.7), 12, 6.5, "RLL"),             # anterior basal
    _T("RB9", "RB8-10", (-0.75, -0.1, -0.7), 12, 7.5, "RLL"),            # lateral basal
    _T("RB10", "RB8-10", (-0.15, -0.75, -0.75), 12, 8.0, "RLL"),         # posterior basal
    _T("LUL", "LMB", (0.75, 0.45, 0.35), 12, 10.5, "LUL"),
    _T("LLL", "LMB", (0.3, -0.2, -1), 10, 10.5, "LLL"),
    _T("LUL.upper", "LUL", (0.3, 0.1, 1), 10, 8.5, "LUL"),               # upper division
    _T("lingula", "LUL", (0.45, 0.8, -0.45), 14, 7.5, "LUL"),
    _T("LB1+2", "LUL.upper", (0.25, -0.5, 1), 12, 6.5, "LUL"),           # apicoposterior
    _T("LB3", "LUL.upper", (0.4, 1.0, 0.15), 12, 6.0, "LUL"),            # anterior
    _T("LB4", "lingula", (0.85, 0.5, -0.15), 10, 5.5, "LUL"),            # superior lingular
    _T("LB5", "lingula", (0.35, 0.75, -0.7), 10, 5.5, "LUL"),            # inferior lingular
    _T("LB6", "LLL", (0.2, -1.0, 0.15), 10, 6.5, "LLL"),                 # superior
    _T("LLL.basal", "LLL", (0.15, -0.05, -1), 12, 9.0, "LLL"),
    _T("LB7+8", "LLL.basal", (0.3, 0.9, -0.45), 12, 6.5, "LLL"),         # anteromedial basal
    _T("LB9+10", "LLL.basal", (0.2, -0.15, -1), 10, 8.0, "LLL"),
    _T("LB9", "LB9+10", (0.75, -0.1, -0.75), 12, 6.5, "LLL"),            # lateral basal
    _T("LB10", "LB9+10", (0.1, -0.75, -0.75), 12, 7.5, "LLL"),           # posterior basal
)

# Porcine lungs: longer trachea, a tracheal bronchus to the right cranial lobe, and monopodial stems (one long
# stem per lung with side branches). Targets reuse the Boyden names of the human segment in the same position
# so every planner/test sees one vocabulary: RB1-3 = right cranial lobe (tracheal bronchus), RB4/5 = right
# middle lobe, RB7 = accessory lobe, RB6/8/9/10 = side branches and tip of the right caudal stem, LB1+2/LB3 =
# cranial part and LB4/5 = caudal part of the left cranial lobe, LB6..LB10 = the left caudal stem. Lobe codes
# map to the human ones (RUL = right cranial, RML = middle, RLL = caudal + accessory, LUL/LLL = left).
_PORCINE = (
    _T("trachea", "", (0, 0, -1), 150, 17.0),
    _T("TB", "trachea", (-0.9, 0.05, -0.2), 12, 9.0, "RUL"),             # tracheal bronchus, above the carina
    _T("trachea.distal", "trachea", (0, 0, -1), 22, 16.0),
    _T("RB1", "TB", (-0.3, 0.2, 1), 12, 6.5, "RUL"),
    _T("RB2", "TB", (-0.6, -0.7, -0.2), 12, 6.0, "RUL"),
    _T("RB3", "TB", (-0.6, 0.6, -0.5), 12, 6.0, "RUL"),
    _T("RMB", "trachea.distal", (-0.45, -0.05, -0.9), 18, 12.5),
    _T("LMB", "trachea.distal", (0.55, -0.05, -0.85), 22, 12.0),
    _T("RML", "RMB", (-0.6, 0.75, -0.3), 10, 7.5, "RML"),
    _T("R.stem1", "RMB", (-0.25, -0.05, -1), 14, 11.0, "RLL"),
    _T("RB4", "RML", (-0.8, 0.5, -0.35), 10, 5.5, "RML"),
    _T("RB5", "RML", (-0.1, 0.9, -0.45), 10, 5.5, "RML"),
    _T("RB7", "R.stem1", (0.3, 0.8, -0.5), 10, 6.0, "RLL"),              # accessory lobe
    _T("R.stem2", "R.stem1", (-0.25, -0.1, -1), 16, 10.0, "RLL"),
    _T("RB6", "R.stem2", (-0.2, -1.0, 0.0), 12, 6.5, "RLL"),
    _T("R.stem3", "R.stem2", (-0.2, -0.05, -1), 16, 9.0, "RLL"),
    _T("RB8", "R.stem3", (-0.7, 0.5, -0.5), 12, 6.0, "RLL"),
    _T("R.stem4", "R.stem3", (-0.2, -0.1, -1), 14, 8.0, "RLL"),
    _T("RB9", "R.stem4", (-0.8, -0.2, -0.55), 12, 6.0, "RLL"),
    _T("RB10", "R.stem4", (-0.2, -0.3, -1), 14, 7.0, "RLL"),
    _T("LUL", "LMB", (0.7, 0.6, 0.1), 10, 8.5, "LUL"),
    _T("L.stem1", "LMB", (0.25, -0.05, -1), 14, 10.5, "LLL"),
    _T("LUL.cranial", "LUL", (0.35, 0.2, 1), 8, 7.0, "LUL"),
    _T("LUL.caudal", "LUL", (0.55, 0.75, -0.4), 10, 6.5, "LUL"),
    _T("LB1+2", "LUL.cranial", (0.3, -0.4, 1), 12, 6.0, "LUL"),
    _T("LB3", "LUL.cranial", (0.45, 0.9, 0.2), 12, 5.5, "LUL"),
    _T("LB4", "LUL.caudal", (0.85, 0.45, -0.2), 10, 5.0, "LUL"),
    _T("LB5", "LUL.caudal", (0.3, 0.7, -0.7), 10, 5.0, "LUL"),
    _T("LB6", "L.stem1", (0.2, -1.0, 0.05), 12, 6.0, "LLL"),
    _T("L.stem2", "L.stem1", (0.2, -0.05, -1), 16, 9.5, "LLL"),
    _T("LB7+8", "L.stem2", (0.3, 0.85, -0.45), 12, 6.0, "LLL"),
    _T("L.stem3", "L.stem2", (0.2, -0.1, -1), 16, 8.5, "LLL"),
    _T("LB9", "L.stem3", (0.8, -0.2, -0.55), 12, 6.0, "LLL"),
    _T("LB10", "L.stem3", (0.2, -0.3, -1), 14, 7.0, "LLL"),
)


@dataclasses.dataclass(frozen=True)
class _Growth:
  r_range: tuple[float, float]     # Kitaoka flow ratio of the minor daughter
  length_ratio: float              # branch length / diameter
  min_diameter: float
  max_depth: int                   # bifurcations below a segmental bronchus
  max_branches: int
  variation: float
  midline_mm: float                # subtrees keep side * x >= this: out of the mediastinum / other lung


def _unit(v) -> np.ndarray:
  v = np.asarray(v, np.float64)
  return v / np.linalg.norm(v)


def _perpendicular(d: np.ndarray, hint: np.ndarray) -> np.ndarray:
  """A unit vector perpendicular to d, in the plane of d and hint when they are not parallel."""
  p = hint - np.dot(hint, d) * d
  if np.linalg.norm(p) < 1e-6:
    p = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
  return _unit(p)


def _rotate(v: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
  """Rodrigues rotation of v about a unit axis."""
  a = np.radians(deg)
  return v * np.cos(a) + np.cross(axis, v) * np.sin(a) + axis * np.dot(axis, v) * (1 - np.cos(a))


def kitaoka_angles(r: float, n: float = KITAOKA_N) -> tuple[float, float]:
  """Optimal branching angles (deg) of the minor (flow ratio r <= 0.5) and major daughter from the parent."""
  c1 = (1 + r ** (4 / n) - (1 - r) ** (4 / n)) / (2 * r ** (2 / n))
  c2 = (1 + (1 - r) ** (4 / n) - r ** (4 / n)) / (2 * (1 - r) ** (2 / n))
  return float(np.degrees(np.arccos(np.clip(c1, -1, 1)))), float(np.degrees(np.arccos(np.clip(c2, -1, 1))))


class _Builder:
  """Appends branches and keeps flat capsule arrays for the clearance test (parents always come first)."""

  def __init__(self, capacity: int):
    self.branches: list[Branch] = []
    self.p0, self.p1 = np.zeros((capacity, 3)), np.zeros((capacity, 3))
    self.r0, self.r1 = np.zeros(capacity), np.zeros(capacity)

  def add(self, parent: int, start, end, d: float, taper: float, name: str, lobe: str, segment: str) -> int:
    i = len(self.branches)
    gen = 0 if parent < 0 else self.branches[parent].generation + 1
    rs = d / 2
    b = Branch(id=i, parent=parent, generation=gen, start=np.asarray(start, float), end=np.asarray(end, float),
               radius_start=rs, radius_end=rs * (1 - taper), name=name, lobe=lobe, segment=segment)
    self.branches.append(b)
    if parent >= 0:
      self.branches[parent].children.append(i)
    self.p0[i], self.p1[i], self.r0[i], self.r1[i] = b.start, b.end, b.radius_start, b.radius_end
    return i

  def clearance(self, start, end, rs: float, re: float, exclude: set[int]) -> float:
    """Smallest wall gap (mm) between a candidate tube and every existing non-adjacent tube.

    Closest points between the candidate's axis and each existing axis (segment-segment, vectorised),
    minus both radii there. The candidate's first 30% is left out: its root necessarily overlaps the
    parent and sibling lumens at the bifurcation.
    """
    keep = np.ones(n := len(self.branches), bool)
    keep[list(exclude)] = False
    if not keep.any():
      return np.inf
    p1 = start + 0.3 * (end - start)
    d1 = end - p1
    p2, d2 = self.p0[:n][keep], (self.p1[:n] - self.p0[:n])[keep]
    r = p1[None] - p2
    a, b, c = d1 @ d1, d2 @ d1, r @ d1
    e, f = np.einsum("nd,nd->n", d2, d2), np.einsum("nd,nd->n", d2, r)
    denom = a * e - b * b
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.maximum(denom, 1e-12), 0, 1), 0.0)
    t = (b * s + f) / np.maximum(e, 1e-12)
    s = np.where(t < 0, np.clip(-c / a, 0, 1), np.where(t > 1, np.clip((b - c) / a, 0, 1), s))
    t = np.clip(t, 0, 1)
    dist = np.linalg.norm(p1[None] + s[:, None] * d1[None] - p2 - t[:, None] * d2, axis=1)
    r_new = rs + (0.3 + 0.7 * s) * (re - rs)
    r_old = self.r0[:n][keep] + t * (self.r1[:n] - self.r0[:n])[keep]
    return float((dist - r_new - r_old).min())


def _taper(rng: np.random.Generator, variation: float) -> float:
  # 5-10% narrowing along a branch; the draw is made even at variation 0 so the stream stays aligned.
  return float(np.clip(0.075 + 0.025 * variation * rng.uniform(-1, 1), 0.05, 0.10))


def _build_template(template, seed: int, salt: int, variation: float, capacity: int) -> _Builder:
  builder = _Builder(capacity)
  ids: dict[str, int] = {}
  for k, t in enumerate(template):
    # One stream per entry so a retry here never shifts the draws of later entries.
    rng = np.random.default_rng([seed, salt, 0, k])
    parent = ids.get(t.parent, -1)
    start = builder.branches[parent].end if parent >= 0 else np.zeros(3)
    segment = t.name if t.name in BOYDEN_SEGMENTS else ""
    for attempt in range(_TEMPLATE_TRIES):
      axis_hint, ang = rng.normal(size=3), rng.normal() * 6.0
      lf, df = np.exp(np.clip(rng.normal(), -2.5, 2.5) * 0.10), np.exp(np.clip(rng.normal(), -2, 2) * 0.04)
      taper = _taper(rng, variation)
      # Later tries shrink the perturbation; the last one is the canonical (collision-free) template.
      v = variation * (1 - attempt / (_TEMPLATE_TRIES - 1))
      d = _unit(t.direction)
      if t.parent:  # the trachea stays on -z: the scope enters along it
        d = _rotate(d, _perpendicular(d, axis_hint), ang * v)
      diam = t.diameter * df ** v
      if parent >= 0:  # a daughter is always narrower than its parent, whatever the perturbation did
        diam = min(diam, 0.92 * 2 * builder.branches[parent].radius_start)
      end = start + d * t.length * lf ** v
      if parent < 0:
        break
      siblings = set(builder.branches[parent].children)
      exclude = siblings | {parent, builder.branches[parent].parent} - {-1}
      if builder.clearance(start, end, diam / 2, diam / 2 * (1 - taper), exclude) > 0.0:
        break
    ids[t.name] = builder.add(parent, start, end, diam, taper, t.name, t.lobe, segment)
  return builder


def _grow_subtrees(builder: _Builder, seed: int, salt: int, g: _Growth) -> None:
  """Kitaoka-style dichotomous growth below every segmental bronchus, breadth first over all segments.

  Breadth-first over the whole tree (not segment after segment) so no segment grabs the free space first.
  """
  queue = collections.deque()
  for b in list(builder.branches):
    if b.segment and b.segment == b.name:
      rng = np.random.default_rng([seed, salt, zlib.crc32(b.name.encode())])
      prev_normal = np.cross(builder.branches[b.parent].direction, b.direction)
      plane_normal = np.cross(b.direction, _perpendicular(b.direction, prev_normal))
      queue.append((b.id, _unit(plane_normal), 0, rng, 1.0 if b.lobe.startswith("L") else -1.0))
  v = g.variation
  while queue:
    pid, normal, depth, rng, side = queue.popleft()
    # Draws first, unconditionally, so a rejected bifurcation never shifts the stream of later ones.
    r = rng.uniform(*g.r_range)
    twist, jitter = rng.normal() * 15.0 * v, rng.normal(size=2) * 4.0 * v
    lens = np.exp(np.clip(rng.normal(size=2), -2, 2) * 0.2 * v)
    tapers = [_taper(rng, v), _taper(rng, v)]
    p = builder.branches[pid]
    if depth >= g.max_depth or len(builder.branches) + 2 > g.max_branches:
      continue
    d0 = 2 * p.radius_start
    diams = (d0 * (1 - r) ** (1 / KITAOKA_N), d0 * r ** (1 / KITAOKA_N))   # (major, minor)
    if diams[1] < g.min_diameter:
      continue
    t_minor, t_major = kitaoka_angles(r)
    thetas = np.clip(np.array([t_major, t_minor]) + jitter, 5.0, MAX_BRANCH_ANGLE_DEG)
    lengths = [max(g.length_ratio * dd * lf, 1.0) for dd, lf in zip(diams, lens)]
    axis = p.direction
    exclude = {pid, p.parent} - {-1}
    best = None
    # Keep the ~90 deg plane turn when possible (flip sides first), then twist the plane, then shorten.
    for scale, group in itertools.product((1.0, 0.6), ((0.0, 180.0), (45.0, -45.0, 135.0, -135.0), (90.0, -90.0))):
      for offset in group:
        nrm = _rotate(normal, axis, twist + offset)
        dirs = [_rotate(axis, nrm, -thetas[0]), _rotate(axis, nrm, thetas[1])]
        ends = [p.end + dd * ll * scale for dd, ll in zip(dirs, lengths)]
        pts = np.stack([p.end * 0.3 + e * 0.7 for e in ends] + ends)
        if np.any(side * pts[:, 0] < g.midline_mm) or np.any(pts[:, 2] > builder.branches[0].start[2] - 30.0):
          continue  # stay in the lung: out of the mediastinum and below the apex
        gap = min(builder.clearance(p.end, e, dd / 2, dd / 2 * (1 - tp), exclude)
                  for e, dd, tp in zip(ends, diams, tapers))
        if gap > 0.5 and (best is None or gap > best[0]):  # a wall between lumens; prefer the roomiest
          best = (gap, dirs, ends, nrm)
      if best is not None:
        break
    if best is None:
      continue  # nowhere to put this bifurcation: the branch stays a terminal bronchiole
    _, dirs, ends, nrm = best
    for k, (dd, e, c, tp) in enumerate(zip(diams, ends, dirs, tapers)):
      cid = builder.add(pid, p.end, e, dd, tp, f"{p.name}.{k + 1}", p.lobe, p.segment)
      # The daughter's own branching plane contains it and the current plane's normal (the ~90 deg turn).
      queue.append((cid, _unit(np.cross(c, nrm)), depth + 1, rng, side))


def _make_tree(template, species: str, seed: int, variation: float, growth: _Growth,
               tree_id: str | None) -> AirwayTree:
  salt = _SALT[species]
  builder = _build_template(template, seed, salt, variation, capacity=growth.max_branches + len(template))
  _grow_subtrees(builder, seed, salt, growth)
  if tree_id is None:
    tree_id = f"{species}-s{seed}" + ("" if variation == 1.0 else f"-v{variation:g}")
  return AirwayTree(builder.branches, species=species, seed=int(seed), tree_id=tree_id)


def make_human_tree(seed: int = 0, *, variation: float = 1.0, min_diameter_mm: float = 2.0,
                    tree_id: str | None = None, max_depth: int = 8, max_branches: int = 1500) -> AirwayTree:
  """Human airway: the Weibel/Boyden template (trachea..segmental bronchi) + Kitaoka subtrees.

  `variation` scales the perturbation of template directions (sigma 6 deg), lengths (10%), diameters (4%),
  and of subtree lengths and angles; 0 gives the canonical template (subtree flow ratios are still drawn).
  """
  growth = _Growth((0.3, 0.5), 3.0, min_diameter_mm, max_depth, max_branches, variation, midline_mm=5.0)
  return _make_tree(_HUMAN, "human", seed, variation, growth, tree_id)


def make_porcine_tree(seed: int = 0, *, variation: float = 1.0, min_diameter_mm: float = 2.0,
                      tree_id: str | None = None, max_depth: int = 8, max_branches: int = 1500) -> AirwayTree:
  """Porcine airway: tracheal bronchus, monopodial stems, more asymmetric (monopodial) subtrees.

  The distal trachea below the tracheal bronchus counts as a branching (generation 1), so porcine main
  bronchi are generation 2. Target names: see the `_PORCINE` template comment. The accessory lobe (RB7)
  wraps behind the heart across the midline, hence the looser midline bound.
  """
  growth = _Growth((0.2, 0.4), 3.5, min_diameter_mm, max_depth, max_branches, variation, midline_mm=-8.0)
  return _make_tree(_PORCINE, "porcine", seed, variation, growth, tree_id)


def default_phantom(seed: int = DEFAULT_PHANTOM_SEED) -> AirwayTree:
  """The human tree used as the phantom (seed 0)."""
  return make_human_tree(seed, tree_id=f"phantom-s{seed}")


def heldout_phantom(seed: int = HELDOUT_PHANTOM_SEED) -> AirwayTree:
  """The separate phantom of the offline benchmark (seed 1000): no training set may use this seed."""
  return make_human_tree(seed, tree_id=f"phantom-heldout-s{seed}")


def tree_for(species: str, seed: int) -> AirwayTree:
  """The tree of a species and seed: for humans the held-out phantom at its seed, otherwise a phantom-family tree."""
  if species == "human":
    return heldout_phantom(seed) if seed == HELDOUT_PHANTOM_SEED else default_phantom(seed)
  if species == "porcine":
    return make_porcine_tree(seed)
  raise ValueError(f"unknown species {species!r}; use human or porcine")


def plan_target_branches(tree: AirwayTree, targets: tuple[str, ...] = DEFAULT_PHANTOM_TARGETS,
                         scope_diameter_mm: float = SCOPE_DIAMETER_MM) -> dict[str, int]:
  """Terminal branch id of the planned path to each target segment.

  From the segment's branch, descend into the child with the larger lumen while the scope still fits it
  (child min diameter >= scope): the path ends at the deepest branch the scope can enter. A segment the
  scope cannot enter at all ends at its deepest ancestor that fits (the paper's physical depth limit).
  """
  out = {}
  for name in targets:
    b = tree.by_name(name)
    if b.min_diameter < scope_diameter_mm:  # never descend again from there: that would enter another segment
      while b.parent >= 0 and b.min_diameter < scope_diameter_mm:
        b = tree.branches[b.parent]
      out[name] = b.id
      continue
    while b.children:
      child = max((tree.branches[c] for c in b.children), key=lambda c: c.min_diameter)
      if child.min_diameter < scope_diameter_mm:
        break
      b = child
    out[name] = b.id
  return out


def mean_diameter_by_generation(tree: AirwayTree) -> dict[int, float]:
  """Mean lumen diameter (mm, average of both ends) of the branches of each generation."""
  sums: dict[int, list[float]] = collections.defaultdict(list)
  for b in tree.branches:
    sums[b.generation].append(b.radius_start + b.radius_end)
  return {g: float(np.mean(v)) for g, v in sorted(sums.items())}


def truncate_tree(tree: AirwayTree, max_generation: int) -> AirwayTree:
  """The tree cut below `max_generation` (ids renumbered): small phantoms for demos and fast tests."""
  keep = [b for b in tree.branches if b.generation <= max_generation]
  new_id = {b.id: i for i, b in enumerate(keep)}
  branches = [dataclasses.replace(b, id=new_id[b.id], parent=new_id.get(b.parent, -1), children=[])
              for b in keep]
  out = AirwayTree(branches, species=tree.species, seed=tree.seed, tree_id=f"{tree.tree_id}-g{max_generation}")
  out.link_children()
  return out
