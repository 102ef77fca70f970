"""Hierarchy "ours": relocalisation on a route's node views, and the veto / resync / dense-prior rules."""
import numpy as np
import pytest

from broncho_jax.actions import Action
from broncho_jax.agents.consensus import Consensus, StrategicProposal
from broncho_jax.agents.navigator import (DenseNavigator, NavigatorConfig, TopologicalLocaliser, bend_loop_side,
                                           lumen_x)
from broncho_jax.metrics.correlation import ncc

F, B, L, R, U, D, S = (int(a) for a in Action)


def views(n=30, seed=0):
  """Distinct smooth-ish frames: blobs at random places (a lumen opening each)."""
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[:64, :85]
  out = []
  for _ in range(n):
    cy, cx = rng.uniform(10, 54), rng.uniform(10, 75)
    img = 200 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 60.0) + 30
    out.append(np.repeat(img[..., None], 3, -1))
  return np.clip(np.asarray(out), 0, 255).astype(np.uint8)


def test_ncc_is_brightness_and_contrast_invariant():
  v = views(3)
  brighter = np.clip(v[0].astype(np.float32) * 0.6 + 40, 0, 255).astype(np.uint8)
  m = ncc(brighter, v)
  assert m[0, 0] > 0.99 and m[0, 1] < 0.9 and m[0, 2] < 0.9


def test_localiser_follows_the_scope_inside_its_window():
  v = views(30)
  loc = TopologicalLocaliser(v, back=4, ahead=6)
  rng = np.random.default_rng(1)
  for k in [0, 1, 3, 6, 9, 8, 12]:   # the scope moves a few nodes per cycle, sometimes back
    noisy = np.clip(v[k] + rng.normal(0, 8, v[k].shape), 0, 255).astype(np.uint8)
    assert loc.localise(noisy)[0] == k
  # Node 25 looks exactly like the live frame, but it lies outside [12 - 4, 12 + 6]: not chosen.
  assert loc.localise(v[25])[0] != 25 and 8 <= loc.k <= 18


def nav(cfg=NavigatorConfig(), actions=None):
  v = views(30)
  acts = actions if actions is not None else [F] * 10 + [R] * 5 + [F] * 14 + [S]
  return DenseNavigator(v, acts, subgoal_nodes=[10, 20, 29], cfg=cfg), v


def walk(n, v, to):
  """The scope at node `to`, passing every third node on the way: its insertion (odometry) and the match."""
  for k in range(0, to + 1, 3):
    n.depth = int(n.node_depth[k])
    n.localiser.localise(v[k], n.depth)
  n.depth = int(n.node_depth[to])


def test_odometry_follows_the_scope_down_a_straight_airway_where_views_look_alike():
  """Every view of a straight airway correlates with the live frame about equally: the index window's match
  stays put while the scope moves on (the reference agent held node 0 for 40 forwards). The insertion depth
  from the executed commands keeps the search where the scope is."""
  rng = np.random.default_rng(3)
  base = views(1)[0].astype(np.float32)
  alike = np.clip(base[None] + rng.normal(0, 6, (24,) + base.shape), 0, 255).astype(np.uint8)
  acts = [F] * 23 + [S]
  blind = DenseNavigator(alike, acts, subgoal_nodes=[23], cfg=NavigatorConfig(odometry=False, off_route=()))
  odo = DenseNavigator(alike, acts, subgoal_nodes=[23], cfg=NavigatorConfig(off_route=()))
  assert odo.node_depth.tolist() == list(range(24))
  live = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
  for _ in range(16):   # 16 forwards, the same-looking frame each time
    for n in (blind, odo):
      n.decide([F, L, R, U, D, B, S], live, 0)
      n.record(F, "reactive")
  k_blind, k_odo = blind.localiser.k, odo.localiser.k
  assert k_blind <= 6 + 6 and 16 - 3 <= k_odo <= 16 + 3, (k_blind, k_odo)
  # ...and a switch there, 7 nodes short of the subgoal, is vetoed by both, but only odometry knows why
  assert odo.decide([S, F, L, R, U, D, B], live, 0)[0].source == "veto"
  # Backwards count too; beyond the plan's deepest node the search holds its last node
  for _ in range(40):
    odo.record(F, "reactive")
  assert odo.localiser.window(odo.depth) == (23, 24)
  odo.record(B, "reactive")
  assert odo.depth == 55


def test_premature_switch_is_vetoed_far_from_the_subgoal_and_not_near_it():
  n, v = nav()
  d, props = n.decide([S, F, U, D, L, R, B], v[2], 0)   # node 2, subgoal 0 at node 10: premature
  assert d.source == "veto" and d.action == F and props == {"veto": F}
  n, v = nav()
  walk(n, v, 9)
  d, props = n.decide([S, F, U, D, L, R, B], v[8], 0)   # 2 nodes short: inside the margin, the switch stands
  assert d is None and props == {}


def test_resync_switches_when_the_scope_is_past_its_subgoal_but_never_at_the_last():
  n, v = nav()
  walk(n, v, 15)
  d, _ = n.decide([F, U, D, L, R, B, S], v[15], 0)      # past node 10 by 5 > 4 nodes
  assert d.source == "resync" and d.action == S
  d, _ = n.decide([F, S, D, L, R, B, U], v[15], 1)      # subgoal 1 at node 20: not yet; the prior (F) agrees
  assert d is None
  n, v = nav()
  walk(n, v, 29)
  d, _ = n.decide([F, U, D, L, R, B, S], v[29], 2)      # the final subgoal: only the agent may end the flight
  assert d is None or d.source != "resync"


def test_dense_prior_is_executed_inside_the_top_k_only():
  n, v = nav()
  walk(n, v, 12)
  d, props = n.decide([F, R, U, D, L, B, S], v[12], 1)  # node 12's prior is Right, ranked 2nd
  assert d.source == "dense_preop" and d.action == R and props == {"dense_preop": R}
  d, props = n.decide([F, U, D, R, L, B, S], v[12], 1)  # ranked 4th: the reactive action stands
  assert d is None and props == {"dense_preop": R}
  off = DenseNavigator(v, [F] * 10 + [R] * 5 + [F] * 14 + [S], [10, 20, 29],
                       NavigatorConfig(dense_prior=False, oversight=False))
  walk(off, v, 12)
  assert off.decide([F, R, U, D, L, B, S], v[12], 1) == (None, {})
  assert off.decide([S, F, U, D, L, R, B], v[12], 2) == (None, {})   # no oversight: no veto either


def test_the_final_nodes_switch_is_no_prior():
  n, _ = nav()
  assert n.prior(29) == F and n.prior(12) == R
  with pytest.raises(ValueError, match="node views"):
    DenseNavigator(views(5), [F] * 4, [3])


def test_an_off_route_view_gives_its_own_planned_action():
  # Node k holds two views: on the line (planned: forward) and off it (planned: the turn back, Right). A live
  # frame that looks like the off-route view of node 12 gets Right, executed at rank 2; one that looks like
  # the on-line view gets the flight's forward.
  on, off = views(30, seed=0), views(30, seed=7)
  acts = np.stack([[F] * 29 + [S], [R] * 29 + [S]], 1)
  n = DenseNavigator(np.stack([on, off], 1), acts, [10, 20, 29])
  assert n.localiser.features.shape[:2] == (30, 2)
  walk(n, on, 12)
  d, _ = n.decide([L, R, F, U, D, B, S], off[12], 1)
  assert (n.localiser.k, n.localiser.v) == (12, 1) and d.source == "dense_preop" and d.action == R
  assert d.info["view"] == 1
  d, props = n.decide([L, R, F, U, D, B, S], on[12], 1)
  assert n.localiser.v == 0 and d.action == F and props == {"dense_preop": F}
  with pytest.raises(ValueError, match="node views"):
    DenseNavigator(np.stack([on, off], 1), acts[:, :1], [10, 20, 29])


def test_critic_ranks_every_differing_candidate_when_asked():
  seen = []

  def critic(hist, candidates, target):
    seen.append(np.asarray(candidates))
    return np.arange(len(candidates), 0, -1, dtype=float), len(candidates) - 1   # the last one wins

  ranked = [F, R, U, D, L, B, S]
  plan = StrategicProposal("llm", (B, B, F, F, F))      # B is 6th: outside the top-5, a conflict
  d = Consensus(critic=critic).decide(ranked, F, plan)
  assert seen[-1][:, 0].tolist() == [B, F] and d.action == F
  d = Consensus(critic=critic, rank_all=True).decide(ranked, F, plan)
  assert seen[-1][:, 0].tolist() == [B, F, R, U, D, L] and seen[-1].shape == (6, 5)
  assert d.action == L and d.source == "critic" and d.info["winner"] == "reactive_topk"


def lumen_views(xs, ys):
  """A bright wall darkening smoothly into one lumen per frame, centred at (x, y) pixels."""
  yy, xx = np.mgrid[:64, :85]
  out = [20 + 160 * (1 - np.exp(-((yy - y) ** 2 + (xx - x) ** 2) / 150.0)) for x, y in zip(xs, ys)]
  return np.repeat(np.asarray(out, np.uint8)[..., None], 3, -1)


def test_lumen_x_is_the_dark_centroid_across_the_width():
  x = lumen_x(lumen_views([10, 42, 75], [30, 30, 30]), quantile=0.05)
  assert x[0] < -0.3 and abs(x[1]) < 0.02 and x[2] > 0.3


def test_servo_reads_the_side_of_a_turn_from_the_images_not_the_node():
  # Every node of the planning flight turns left, its lumen centred; the scope has turned too far left, so the
  # lumen it sees sits right of the plan's. A reactive agent that turns left again (the wrong way) is overruled
  # by the servo's right turn, ranked 2nd; without the servo the node's left agrees with it and nothing changes.
  ys = [8 + 2 * k for k in range(20)]
  v = lumen_views([42] * 20, ys)
  live = lumen_views([62], [ys[5]])[0]
  acts = [L] * 19 + [S]
  on = DenseNavigator(v, acts, [19], NavigatorConfig(oversight=False, servo=True))
  on.localiser.reset(5)
  d, props = on.decide([L, R, F, U, D, B, S], live, 0)
  assert d.source == "dense_preop" and d.action == R and d.info["servo_dx"] > 0.05 and props == {"dense_preop": R}
  off = DenseNavigator(v, acts, [19], NavigatorConfig(oversight=False))   # the default
  off.localiser.reset(5)
  assert off.decide([L, R, F, U, D, B, S], live, 0) == (None, {})
  on.localiser.reset(5)   # lumen where the plan has it: the node's left stands
  assert on.decide([L, R, F, U, D, B, S], lumen_views([42], [ys[5]])[0], 0) == (None, {})


def test_heading_turns_back_once_the_scope_has_turned_further_than_the_plan():
  v = views(30)
  acts = [F] * 5 + [R, R] + [F] * 22 + [S]   # the plan turns right twice at nodes 5-6, else goes straight
  on = DenseNavigator(v, acts, [10, 29], NavigatorConfig(oversight=False, heading=True))
  for a in (L, L, L):                          # the scope was turned left three times (the plan: never)
    on.record(a)
  on.localiser.reset(3)
  d, _ = on.decide([L, R, F, U, D, B, S], v[3], 0)   # the plan owes +3 (right): the turn back
  assert d.source == "dense_preop" and d.action == R and d.info["heading_owed"] == 3
  off = DenseNavigator(v, acts, [10, 29], NavigatorConfig(oversight=False))
  off.localiser.reset(3)
  assert off.decide([L, R, F, U, D, B, S], v[3], 0)[0].action == F   # the node's own prior, ranked 3rd
  on.record(R), on.record(R)                   # net turns now -1
  on.localiser.reset(0)
  d, _ = on.decide([L, R, F, U, D, B, S], v[0], 0)   # node 0 + lookahead 2: the plan has 0 turns, owed 1
  assert d.action == F and "heading_owed" not in d.info
  on.reset()
  assert on.turns == 0


def test_bend_loop_side_is_the_strategic_bend_of_a_two_cycle_loop_only():
  rl = [(R, "dense_preop"), (L, "reactive"), (R, "dense_preop"), (L, "reactive")]
  assert bend_loop_side(rl) == R
  assert bend_loop_side([(U, "reactive"), (D, "commit"), (U, "reactive"), (D, "commit")]) == D
  assert bend_loop_side(rl[:3]) is None                                       # three cycles are no loop yet
  assert bend_loop_side([(R, "reactive"), (L, "reactive")] * 2) is None      # the agent alone: no side to take
  assert bend_loop_side([(R, "dense_preop"), (L, "reactive"), (R, "dense_preop"), (F, "reactive")]) is None
  assert bend_loop_side([(R, "dense_preop"), (U, "reactive")] * 2) is None   # not reverses of each other
  assert bend_loop_side([(F, "dense_preop"), (B, "reactive")] * 2) is None   # translations: not a bend loop
  assert bend_loop_side([(R, "dense_preop"), (L, "reactive"), (R, "reactive"), (L, "dense_preop")]) is None


def test_localiser_hysteresis_holds_the_match_against_a_look_alike_until_it_clearly_wins():
  v = views(10, seed=3)
  mix = lambda w: np.clip(w * v[5].astype(np.float32) + (1 - w) * v[6], 0, 255).astype(np.uint8)
  flicker = [mix(0.53), mix(0.47)] * 3            # the live frame halfway between nodes 5 and 6
  plain, held = TopologicalLocaliser(v), TopologicalLocaliser(v, switch_margin=0.05)
  plain.reset(5), held.reset(5)
  assert [plain.localise(f)[0] for f in flicker] == [5, 6] * 3            # no margin: the match flips every cycle
  assert [held.localise(f)[0] for f in flicker] == [5] * 6
  assert held.localise(mix(0.1))[0] == 6                                 # node 6 clearly ahead: the match moves


def test_commit_breaks_a_two_cycle_loop_by_holding_the_plans_bend_then_lets_go():
  acts = [F] * 29 + [S]                    # every node's prior is forward: only the commit can give Right
  on = DenseNavigator(views(30), acts, [29], NavigatorConfig(oversight=False, commit_cycles=2))
  off = DenseNavigator(views(30), acts, [29], NavigatorConfig(oversight=False))
  for n in (on, off):
    for a, src in [(R, "dense_preop"), (L, "reactive"), (R, "dense_preop"), (L, "reactive")]:
      n.record(a, src)
  live = views(30)[3]
  d, props = on.decide([L, R, F, U, D, B, S], live, 0)          # the agent undoes the bend again: refused
  assert d.source == "commit" and d.action == R and props == {"commit": R}
  assert off.decide([L, R, F, U, D, B, S], live, 0)[0].action == F   # without: the node's forward, rank 3
  on.record(R, "commit")
  assert on.decide([L, U, D, F, R, B, S], live, 0)[0] is None        # Right outside the top-3: not forced
  on.record(F, "reactive")                 # the loop is broken: no new commit
  assert on.commit is None and on.decide([L, R, F, U, D, B, S], live, 0)[0].action == F   # two cycles: let go
