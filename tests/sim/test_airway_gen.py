"""Procedural airway trees: structure, anatomy, Kitaoka rules, seeding and planned target paths."""
import numpy as np
import pytest

from broncho_jax.actions import SCOPE_DIAMETER_MM
from broncho_jax.sim import airway_gen as ag

LOBES = {"RUL", "RML", "RLL", "LUL", "LLL"}


@pytest.fixture(scope="module")
def human():
  return ag.default_phantom()


@pytest.fixture(scope="module")
def porcine():
  return ag.make_porcine_tree(0)


@pytest.fixture(scope="module", params=["human", "porcine"])
def tree(request, human, porcine):
  return human if request.param == "human" else porcine


def _angle_deg(u, v):
  return float(np.degrees(np.arccos(np.clip(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def _is_subtree(b):
  return bool(b.segment) and b.segment != b.name


# --- structure ---------------------------------------------------------------------------------------
def test_ids_parents_children_consistent(tree):
  assert tree.root.name == "trachea" and tree.root.parent == -1
  np.testing.assert_allclose(tree.root.direction, [0, 0, -1], atol=1e-9)
  for i, b in enumerate(tree.branches):
    assert b.id == i
    if i:
      assert 0 <= b.parent < i
      assert i in tree.branches[b.parent].children
    for c in b.children:
      assert tree.branches[c].parent == i


def test_generations_count_real_branchings(tree):
  for b in tree.branches[1:]:
    p = tree.branches[b.parent]
    # Every internal branch of a generated tree bifurcates (or trifurcates): no pass-through pieces.
    assert len(p.children) >= 2
    assert b.generation == p.generation + 1


def test_children_start_at_parent_end_and_narrow(tree):
  for b in tree.branches[1:]:
    p = tree.branches[b.parent]
    np.testing.assert_allclose(b.start, p.end, atol=1e-9)
    assert b.radius_start < p.radius_start
  taper = np.array([1 - b.radius_end / b.radius_start for b in tree.branches])
  assert taper.min() >= 0.05 - 1e-9 and taper.max() <= 0.10 + 1e-9


def test_boyden_names_exactly_once(tree):
  names = [b.name for b in tree.branches]
  assert len(set(names)) == len(names)
  for s in ag.BOYDEN_SEGMENTS:
    assert names.count(s) == 1
    assert tree.by_name(s).segment == s
  assert sorted(tree.segment_names()) == sorted(ag.BOYDEN_SEGMENTS)
  for b in tree.branches:
    if b.segment:  # every segmental/subsegmental branch lies in a lobe, as do their descendants
      assert b.lobe in LOBES and b.lobe[0] == b.segment[0]
    if b.name in LOBES:
      for c in b.children:
        assert tree.branches[c].lobe == b.name


def test_human_template_dimensions(human):
  t, rmb, lmb = human.root, human.by_name("RMB"), human.by_name("LMB")
  assert 17.0 <= 2 * t.radius_start <= 20.0 and 100.0 <= t.length <= 125.0
  a_r, a_l = _angle_deg(rmb.direction, t.direction), _angle_deg(lmb.direction, t.direction)
  assert rmb.radius_start > lmb.radius_start and rmb.length < lmb.length and a_r < a_l
  assert 15 <= a_r <= 35 and 35 <= a_l <= 55
  assert rmb.end[0] < 0 < lmb.end[0]  # +x is patient left


def test_segment_directions_are_anatomical(human):
  d = {s: human.by_name(s).direction for s in ag.BOYDEN_SEGMENTS}
  for s in ag.BOYDEN_SEGMENTS:
    assert np.sign(human.by_name(s).end[0]) == (-1 if s.startswith("R") else 1)
  assert d["RB1"][2] > 0.7 and d["LB1+2"][2] > 0.5       # apical: up
  assert d["RB2"][1] < -0.5 and d["RB3"][1] > 0.5        # posterior / anterior
  assert d["RB6"][1] < -0.7 and d["LB6"][1] < -0.7       # superior segments of the lower lobes run posterior
  assert d["RB5"][0] > d["RB4"][0]                       # medial vs lateral (right: medial is +x)
  assert d["RB10"][1] < -0.4 and d["RB10"][2] < -0.4     # posterior basal: back and down
  assert d["RB8"][1] > 0.4 and d["LB7+8"][1] > 0.4       # anterior basal


def test_subtrees_follow_kitaoka(human):
  assert ag.kitaoka_angles(0.5)[0] == pytest.approx(34.9, abs=0.05)  # ANCHORS' value for r = 0.5
  for p in human.branches:
    kids = [human.branches[c] for c in p.children]
    if not kids or not _is_subtree(kids[0]):
      continue
    assert len(kids) == 2
    ratio = [2 * k.radius_start / (2 * p.radius_start) for k in kids]
    # Flow is split in r : 1-r with d ~ flow^(1/2.8), and the minor daughter carries r in [0.3, 0.5].
    assert sum(x ** 2.8 for x in ratio) == pytest.approx(1.0, abs=1e-9)
    assert 0.3 - 1e-9 <= min(ratio) ** 2.8 <= 0.5 + 1e-9
    for k in kids:
      assert _angle_deg(k.direction, p.direction) <= ag.MAX_BRANCH_ANGLE_DEG + 1e-6
      assert 2 * k.radius_start >= 2.0  # min_diameter_mm
  ld = np.array([b.length / (2 * b.radius_start) for b in human.branches if _is_subtree(b)])
  assert 2.4 <= np.median(ld) <= 3.6


def test_subtree_lumens_keep_clear_of_other_branches(human):
  c = human.capsule_arrays()
  p0, p1, r0, r1 = (c[k].astype(np.float64) for k in ("p0", "p1", "r0", "r1"))
  t = np.linspace(0.3, 1.0, 12)
  for b in human.branches:
    if not _is_subtree(b):
      continue
    q = b.start + t[:, None] * (b.end - b.start)
    rq = b.radius_start + t * (b.radius_end - b.radius_start)
    # Each bifurcation was placed against everything grown before it except its parent and grandparent;
    # the two daughters share their root, which is the bifurcation itself.
    older = np.arange(b.id)
    older = older[~np.isin(older, [b.parent, human.branches[b.parent].parent] + human.branches[b.parent].children)]
    a, ab = p0[older], p1[older] - p0[older]
    u = np.clip(np.einsum("knd,nd->kn", q[:, None] - a, ab) / np.einsum("nd,nd->n", ab, ab), 0, 1)
    dist = np.linalg.norm(q[:, None] - a - u[..., None] * ab, axis=-1)
    assert (dist - r0[older] - u * (r1 - r0)[older] - rq[:, None]).min() > 0.0, b.name


def test_size_and_branch_cap(human):
  assert 300 <= len(human) <= 1500
  assert len(ag.make_human_tree(0, max_branches=200)) <= 200
  assert len(ag.make_human_tree(0, max_depth=0)) == 33  # the template alone


def test_mean_diameter_approaches_weibel(human):
  md = ag.mean_diameter_by_generation(human)
  assert md[0] == pytest.approx(ag.WEIBEL_DIAMETER_MM[0], rel=0.1)
  assert all(md[g + 1] < md[g] for g in range(7))
  assert 3.0 <= md[5] <= 5.0 and 2.5 <= md[6] <= 4.0


# --- seeding -----------------------------------------------------------------------------------------
def test_seeded_determinism():
  a, b = ag.make_human_tree(3).to_dict(), ag.make_human_tree(3).to_dict()
  assert a == b
  c = ag.make_human_tree(4).to_dict()
  assert [x["end"] for x in c["branches"][:33]] != [x["end"] for x in a["branches"][:33]]


def test_zero_variation_is_the_canonical_template():
  t0, t1 = ag.make_human_tree(0, variation=0.0), ag.make_human_tree(7, variation=0.0)
  for x, y in zip(t0.branches[:33], t1.branches[:33]):
    np.testing.assert_array_equal(x.end, y.end)
  assert ag.make_human_tree(7).by_name("RB1").end.tolist() != t1.by_name("RB1").end.tolist()


def test_phantom_seeds():
  assert ag.default_phantom().seed == ag.DEFAULT_PHANTOM_SEED == 0
  held = ag.heldout_phantom()
  assert held.seed == ag.HELDOUT_PHANTOM_SEED != ag.DEFAULT_PHANTOM_SEED and held.tree_id != "phantom-s0"


# --- planned target paths ----------------------------------------------------------------------------
def test_default_targets():
  t = ag.DEFAULT_PHANTOM_TARGETS
  assert len(t) == 17 == len(set(t)) and set(t) < set(ag.BOYDEN_SEGMENTS)
  assert {"LB5", "LB10", "RB2", "RB5", "RB10"} <= set(t)  # the paper's artifact trials


def test_planned_paths_fit_the_scope(tree):
  plan = ag.plan_target_branches(tree, ag.BOYDEN_SEGMENTS)
  gens = []
  for seg, tid in plan.items():
    path = tree.path_to(tid)
    seg_id = tree.by_name(seg).id
    assert seg_id in path
    assert all(tree.branches[i].min_diameter >= SCOPE_DIAMETER_MM for i in path[path.index(seg_id):])
    assert all(tree.branches[c].min_diameter < SCOPE_DIAMETER_MM for c in tree.branches[tid].children)
    assert tree.branches[tid].segment == seg and tree.branches[tid].generation >= 3
    gens.append(tree.branches[tid].generation)
  assert min(gens) <= 4 and max(gens) >= 7 and 4.5 <= np.mean(gens) <= 7.0


def test_plan_follows_the_larger_daughter(human):
  plan = ag.plan_target_branches(human)
  assert set(plan) == set(ag.DEFAULT_PHANTOM_TARGETS)
  for tid in plan.values():
    for i in human.path_to(tid)[1:]:
      b = human.branches[i]
      sib = [human.branches[c] for c in human.branches[b.parent].children]
      if _is_subtree(b):
        assert b.min_diameter == max(s.min_diameter for s in sib)
  # A wider scope stops earlier on the same path (at an ancestor where it cannot enter the segment).
  wide = ag.plan_target_branches(human, scope_diameter_mm=6.0)
  assert any(human.branches[wide[s]].segment == "" for s in plan)
  for s in plan:
    assert wide[s] in human.path_to(plan[s])
    assert human.branches[wide[s]].min_diameter >= 6.0


# --- porcine -----------------------------------------------------------------------------------------
def test_porcine_has_a_tracheal_bronchus(porcine, human):
  assert porcine.species == "porcine"
  tb = porcine.by_name("TB")
  assert tb.parent == 0 and tb.lobe == "RUL" and tb.end[0] < 0
  carina = porcine.by_name("trachea.distal").end
  assert tb.start[2] > carina[2] + 10.0                       # leaves the trachea above the carina
  assert {porcine.branches[c].name for c in porcine.by_name("trachea.distal").children} == {"RMB", "LMB"}
  assert -carina[2] > -human.root.end[2] + 30.0                # longer trachea
  assert {porcine.by_name(s).parent for s in ("RB1", "RB2", "RB3")} == {tb.id}


def test_truncate_tree(human):
  small = ag.truncate_tree(human, 2)
  assert len(small) == 7 and small.max_generation() == 2
  assert [b.name for b in small.branches] == [b.name for b in human.branches if b.generation <= 2]
  assert all(small.branches[c].parent == b.id for b in small.branches for c in b.children)
