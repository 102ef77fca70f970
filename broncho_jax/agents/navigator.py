"""Hierarchy "ours": dense preoperative priors looked up where the scope is, and oversight of the subgoal switch.

The paper's preop guidance holds one prior per sparse keyframe and looks it up by the agent's own subgoal
counter: a late or early switch makes the prior stale or ahead of the scope, and nothing can correct the
counter. Here the strategic side keeps a topological map of the planned route, as ViNT's navigate.py does:
one node per step of the planning flight, and every cycle it relocalises the live frame among the nodes within
[k - back, k + ahead] of its last node k, nearest by normalised correlation (metrics/correlation.py). Each
node holds several virtual views (eval/route_map.py): the flight's own pose and that pose after one or two
bends each way (`off_route`), each with the planned action from that pose (the planner's path-following rule
on the preoperative centreline). The match gives the node k and the view v; the prior is view v's action, so
a scope that has turned off the planned line gets the turn back, which no on-line node holds. From there:

  veto      the reactive agent's top-1 is switch while the scope is still more than `veto_margin` nodes short
            of the active subgoal's node: the switch is premature; the dense prior (if in the reactive top-K)
            or the reactive agent's best motion is executed instead;
  resync    the scope is past the active subgoal's node (by more than `resync_margin` nodes, or at it with a
            switch inside the reactive top-K) and the agent has not switched: the strategic side switches, so
            the subgoal counter follows the scope. Never at the final subgoal: a switch there ends the flight,
            and only the reactive agent's own switch (which `veto` still guards) may end it;
  dense     the node's prior, when it differs from the reactive top-1 and lies inside the reactive top-K:
            executed (the paper's consensus rule, applied at every cycle instead of on triggers, since the
            prior now describes the place the scope is at). Outside the top-K the reactive action stands: a
            prior is never forced against what the camera shows;
  servo     (an option, off: it did not help) the side of a left/right turn read from the images, not the node:
            when the node's prior or the reactive top-1 is a left/right turn and the live lumen (centroid of the
            darkest `servo_quantile` of the grey frame) sits more than `servo_margin` of the frame width right
            (left) of the lumen in the view of node k + `servo_lookahead`, the prior is right (left). Why it was
            tried: the node's action is the planning flight's, from the planning flight's pose; once the scope
            has turned too far, the node still says "left" where the scope must come back right, and a mirrored
            agent says "left" too. On the mirrored-1.0 flights of RB1 and LB9 without it, the offset's sign
            matched the expert's side on 232 of 241 left/right cycles, but 202 of those were one stuck RB1
            stretch (offset 0.74, the lumen at the frame's edge); at the splits themselves the two openings make
            the centroid ambiguous. Flown (quick targets, mirrored 1.0): margin 0.05 0/3 (the localiser then
            swings between look-alike nodes and the side flips every cycle), 0.3 1/3 (RB1 caught in a two-cycle
            left/right loop between nodes 65 and 67), the same 1/3 as without.
  heading   (an option, off: it did not help) dead reckoning of the left/right turns against the plan's:
            the planning flight's net right-minus-left turns up to node k + `heading_lookahead`, minus the net
            turns executed so far (`record`, called by the controller with every executed action). When the
            reactive top-1 is a left/right turn and the scope has turned `heading_margin` or more steps further
            to one side than the plan had by then, the prior is the turn back. The relocalised node's own
            action cannot do this: on RB1's mirrored flight, 203 of 207 near-split cycles whose expert label
            was left/right had that label at no node within 8 of the match (the scope off the plan's line,
            which the plan never had to correct); the node neither lagged nor led (LB9: 15 of 30 at the node
            itself, 6 one node on).
            Flown (quick targets, mirrored 1.0): 1/3, as without. It never fired on RB1: while the scope
            over-turned left, the matched node ran on 67 -> 82 (the plan's later views, taken after its own left
            turns, look like the over-turned live view), so the plan's turns kept pace with the executed ones.
Two remedies for the two-cycle left/right loop (the scope back at the same pose every two cycles, so the same
frames give the same decisions for ever; before the off-route views it held RB1, RB4 and LB3 at mirrored 1.0,
the matched node flipping 67/68 and the prior with it). With the off-route views and the stagnation rule's
precedence, the small targets fly mirrored 1.0 and random 0.3 at 5/5 without either; loops still occur (cycles
ending an A, reverse(A), A, reverse(A) run of bends: 46 of 862 at mirrored 1.0, 38 of 963 at random 0.3) and
end with a forward (at mirrored 1.0, 9 of 14 the stagnation rule's, 5 the reactive agent's). Measured on the
small targets (experiments/hierarchy_curve.py:small, ours only; successes of 5, without -> with):
  switch_margin  (on, 0.02) hysteresis of the localisation: the matched node and view stay unless another in
            the window beats their similarity on the live frame by the margin (the remedy for ViNT's
            closest-node flicker). Random 0.5: 3 -> 5 (cycles 1135 -> 1104, loop cycles 39 -> 17); random 0.4:
            4 -> 4 (loop cycles 18 -> 14); random 0.3: 5 -> 5 (cycles 963 -> 916, view changes 468 -> 420,
            loop cycles 38 -> 12); random 0.2: 5 -> 5 (loop cycles 8 with); random 0.1: 5 -> 5 (the full
            curve, 8780a93); mirrored 1.0: 5 -> 5 but longer (cycles 862 -> 900, view changes 394 -> 416, loop
            cycles 46 -> 71). Five targets a row: two successes gained, none lost, is weak evidence; it is kept
            because it lost nothing.
  commit_cycles  (off, 0) breaking the loop (`bend_loop_side`): when the last four executed actions are such a
            run, one bend the reactive agent's and the other the strategic side's, the strategic bend is
            executed for the next `commit_cycles` cycles whenever the reactive top-1 is its reverse and it lies
            inside the reactive top-K. At 4 (without hysteresis): mirrored 1.0 5 -> 4. All 16 commits were in
            the expert's acceptable set and loop cycles fell from 46 to 19, RB1 144 cycles instead of 151; but
            RB4, from its first commit (step 100) on, flew another path into a wrong branch (step 210, max
            generation 4 of 5). Random 0.4: 4 -> 5; random 0.5: 3 -> 3; random 0.3: 5 -> 5 (one commit, RB1,
            not acceptable; the other flights unchanged: their loops were the reactive agent's own, which the
            rule leaves alone); random 0.2: 5 -> 5. One gained, one lost: no evidence that it helps.
Odometry (on): the localiser searches the nodes whose planned insertion depth is within `depth_back` /
`depth_ahead` forward steps of the scope's own (its executed forwards minus backwards, `record`), not the
index window around its last match. Everything above was measured on the controllable agents, which fly the
planning flight's own poses whenever they are right, so the true node's view matched at ~1.0 and beat its
neighbours. The trained reference agent flies its own line: down the trachea every view correlated 0.97-0.98
with the live frame, the match (held by the hysteresis) stayed at node 0 for RB4's first 40 forwards, the
scope left the index window for good, and the veto then blocked every switch (ours 0/17 on the held-out
phantom, mean max generation 1.53). With odometry: ours 16/17 (5.53) with the warp-prior critic, 17/17 (5.59,
the expert's figures) without it; the hierarchy curve's rows stay within one flight of the index window's
(random 0.3 and 0.5: 5 -> 4 of 5; the others equal).
Each part is an option (`NavigatorConfig`) so an ablation can switch it off. `decide` returns (a Decision or
None when the reactive agent and the paper's rules should decide the cycle, the proposals made this cycle by
component) so the caller's decision log can count who proposed what. Numpy and rank-0 leaves only.
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np

from broncho_jax.actions import NUM_ACTIONS, OPPOSED, Action
from broncho_jax.agents.consensus import Decision
from broncho_jax.metrics.correlation import ncc_features

SWITCH, LEFT, RIGHT, UP, DOWN = (int(Action.SWITCH), int(Action.LEFT), int(Action.RIGHT), int(Action.UP),
                                 int(Action.DOWN))
# The off-route views of every node (eval/route_map.py): one and two bends each way off the planned line.
OFF_ROUTE = ((LEFT,), (RIGHT,), (UP,), (DOWN,), (LEFT, LEFT), (RIGHT, RIGHT), (UP, UP), (DOWN, DOWN))


@dataclasses.dataclass(frozen=True)
class NavigatorConfig:
  dense_prior: bool = True
  off_route: tuple = OFF_ROUTE    # bend sequences whose views each node also holds; () = the flight's only
  oversight: bool = True          # veto and resync together
  topk: int = 3                   # the paper's preop top-3
  back: int = 4                   # nodes searched behind / ahead of the last one: the scope moves about one
  ahead: int = 6                  # node per cycle, so a narrow window keeps look-alike views far away out
  veto_margin: int = 4
  resync_margin: int = 4
  servo: bool = False
  servo_quantile: float = 0.1     # the darkest tenth of the frame: the far lumen, in both styles
  servo_lookahead: int = 1        # the view one node on: where the turn is heading
  servo_margin: float = 0.05      # of the frame width (about 4 pixels at 85)
  heading: bool = False
  heading_lookahead: int = 2      # the plan's turns a little ahead count: a turn is due before its node
  heading_margin: int = 2         # steps; one step of slack for the localiser's node jitter
  switch_margin: float = 0.02     # hysteresis: a new node/view must beat the current one's similarity by this
  commit_cycles: int = 0          # on a two-cycle bend loop, hold the strategic side's bend this many cycles
  odometry: bool = True           # search the nodes at the scope's insertion depth (TopologicalLocaliser.window)
  depth_back: int = 3             # forward steps (2 mm each) of slack behind / ahead of the executed insertion:
  depth_ahead: int = 3            # blocked forwards at a wall and the plan's own back-and-forth


def lumen_x(frames: np.ndarray, quantile: float = 0.1) -> np.ndarray:
  """Horizontal centroid in [-0.5, 0.5] of the darkest `quantile` of each grey frame ((N, H, W, 3) or (H, W, 3)
  uint8): where the far lumen is. Dark is deep in both the live and the virtual style; the texture is not."""
  g = np.asarray(frames, np.float32)
  g = (g[None] if g.ndim == 3 else g).mean(-1)
  n, _, w = g.shape
  flat = g.reshape(n, -1)
  dark = flat <= np.quantile(flat, quantile, axis=1, keepdims=True)
  xs = np.broadcast_to(np.arange(w, dtype=np.float32)[None, None], g.shape).reshape(n, -1)
  return (dark * xs).sum(1) / np.maximum(dark.sum(1), 1) / w - 0.5


def bend_loop_side(executed: list[tuple[int | None, str]]) -> int | None:
  """The strategic side's bend of a two-cycle loop, or None. `executed` is the last four (action, source)
  pairs; a loop is A, reverse(A), A, reverse(A) with A a bend, i.e. the scope back at the same pose every two
  cycles, where the same frames give the same decisions for ever. When one of the two bends came from the
  reactive agent and the other from the strategic side, the strategic side's is returned: the reactive agent
  is undoing the plan's correction."""
  if len(executed) < 4:
    return None
  (a0, s0), (a1, s1), (a2, s2), (a3, s3) = executed[-4:]
  if a0 not in (LEFT, RIGHT, UP, DOWN) or a1 != int(OPPOSED[Action(a0)]) or (a2, a3) != (a0, a1):
    return None
  reactive = {a for a, s in ((a0, s0), (a1, s1), (a2, s2), (a3, s3)) if s == "reactive"}
  strategic = {a for a, s in ((a0, s0), (a1, s1), (a2, s2), (a3, s3)) if s != "reactive"}
  if len(reactive) == 1 and len(strategic) == 1 and reactive != strategic:
    return strategic.pop()
  return None


class TopologicalLocaliser:
  """The nearest view of a route's nodes to a live frame, searched around the last node. `node_views` is
  (N, H, W, 3) (one view per node) or (N, V, H, W, 3) (V views per node: on the route, then off it); the match
  sets the node `k` and the view `v`."""

  def __init__(self, node_views: np.ndarray, back: int = 4, ahead: int = 6, switch_margin: float = 0.0,
               node_depth: np.ndarray | None = None):
    views = np.asarray(node_views)
    views = views[:, None] if views.ndim == 4 else views
    n, v = views.shape[:2]
    self.features = ncc_features(views.reshape((n * v,) + views.shape[2:])).reshape(n, v, -1)
    self.back, self.ahead = int(back), int(ahead)
    self.switch_margin = float(switch_margin)
    self.node_depth = None if node_depth is None else np.asarray(node_depth, np.int64)
    self.k, self.v = 0, 0

  def reset(self, k: int = 0) -> None:
    self.k, self.v = int(k), 0

  def window(self, depth: int | None = None) -> tuple[int, int]:
    """Nodes [lo, hi) searched. By index around the last match; with `depth` (the scope's insertion, in
    forward steps, from its own executed commands) the nodes whose planned insertion is within `back` steps
    behind to `ahead` steps ahead of it. Why odometry: down a straight airway the live frame correlates
    about equally (0.97-0.98) with every view of it, so the index window's match stays where it is while the
    scope moves on, and leaves the window for good (measured: the reference agent's RB4 flight held node 0
    for its first 40 forwards). The insertion depth is known to the robot without any sensor."""
    if depth is None or self.node_depth is None:
      return max(0, self.k - self.back), min(len(self.features), self.k + self.ahead + 1)
    inside = np.flatnonzero((self.node_depth >= depth - self.back) & (self.node_depth <= depth + self.ahead))
    if not len(inside):   # beyond the plan's deepest node (or before its first): its nearest end
      end = len(self.features) - 1 if depth > self.node_depth[-1] else 0
      return end, end + 1
    return int(inside[0]), int(inside[-1]) + 1

  def localise(self, frame: np.ndarray, depth: int | None = None) -> tuple[int, float]:
    lo, hi = self.window(depth)
    sims = self.features[lo:hi] @ ncc_features(frame)[0]            # (window, V)
    k, v = np.unravel_index(int(np.argmax(sims)), sims.shape)
    # Hysteresis (switch_margin > 0): the current match stays unless another beats it on this frame by the
    # margin, so two look-alike nodes or views cannot take turns cycle by cycle (ViNT's closest-node flicker).
    if lo <= self.k < hi:
      held = float(sims[self.k - lo, self.v])
      if float(sims[k, v]) - held < self.switch_margin:
        return self.k, held
    self.k, self.v = lo + int(k), int(v)
    return self.k, float(sims.max())


class DenseNavigator:
  """One scope's dense priors and switch oversight (module docstring)."""

  def __init__(self, node_views: np.ndarray, node_actions, subgoal_nodes, cfg: NavigatorConfig = NavigatorConfig()):
    """node_views (N, H, W, 3) with node_actions (N,), or (N, V, H, W, 3) with (N, V): the planned action from
    each view's pose (eval/route_map.py); view 0 is the planning flight's own."""
    node_views = np.asarray(node_views)
    self.node_actions = np.asarray(node_actions, np.int64)
    if node_views.ndim == 4:
      node_views, self.node_actions = node_views[:, None], self.node_actions.reshape(-1, 1)
    self.subgoal_nodes = np.asarray(subgoal_nodes, np.int64)
    if node_views.shape[:2] != self.node_actions.shape or not len(self.subgoal_nodes):
      raise ValueError(f"node views {node_views.shape[:2]} for node actions {self.node_actions.shape}, "
                       f"{len(self.subgoal_nodes)} subgoal nodes")
    if self.node_actions.min() < 0 or self.node_actions.max() >= NUM_ACTIONS:
      raise ValueError(f"node actions must be in 0..{NUM_ACTIONS - 1}")
    if not 1 <= cfg.topk <= NUM_ACTIONS:
      raise ValueError(f"topk must be in 1..{NUM_ACTIONS}, got {cfg.topk}")
    self.cfg = cfg
    # The planned insertion before each node, in forward steps: the planning flight's forwards minus backwards.
    on = self.node_actions[:, 0]
    moves = (on == int(Action.FORWARD)).astype(np.int64) - (on == int(Action.BACKWARD)).astype(np.int64)
    self.node_depth = np.concatenate([[0], np.cumsum(moves)[:-1]])
    self.depth = 0
    back, ahead = (cfg.depth_back, cfg.depth_ahead) if cfg.odometry else (cfg.back, cfg.ahead)
    self.localiser = TopologicalLocaliser(node_views, back, ahead, cfg.switch_margin,
                                          node_depth=self.node_depth if cfg.odometry else None)
    self.node_x = lumen_x(node_views[:, 0], cfg.servo_quantile) if cfg.servo else None
    # Net right-minus-left turns of the planning flight before each node (index N: the whole flight).
    on = self.node_actions[:, 0]
    side = (on == RIGHT).astype(int) - (on == LEFT).astype(int)
    self.plan_turns = np.concatenate([[0], np.cumsum(side)])
    self.turns = 0
    self.executed = collections.deque(maxlen=4)   # (action, source) of the last cycles, for the loop detector
    self.commit, self.commit_left = None, 0

  def reset(self) -> None:
    self.localiser.reset(0)
    self.turns, self.depth = 0, 0
    self.executed.clear()
    self.commit, self.commit_left = None, 0

  def record(self, action, source: str = "") -> None:
    """The action executed this cycle and who decided it, for the heading's dead reckoning and the loop
    detector."""
    self.turns += int(action == RIGHT) - int(action == LEFT) if action is not None else 0
    self.depth += int(action == int(Action.FORWARD)) - int(action == int(Action.BACKWARD)) if action is not None else 0
    self.executed.append((None if action is None else int(action), source))
    if self.cfg.commit_cycles and self.commit is None:
      self.commit = bend_loop_side(list(self.executed))
      self.commit_left = self.cfg.commit_cycles if self.commit is not None else 0

  def prior(self, k: int, v: int = 0) -> int:
    """The planned motion from view v of node k; a switch there (a subgoal's node, the final one) is no motion,
    so the node before it is used."""
    a = int(self.node_actions[k, v])
    return a if a != SWITCH or k == 0 else self.prior(k - 1, v)

  def decide(self, ranked, frame: np.ndarray, subgoal_index: int) -> tuple[Decision | None, dict]:
    ranked = [int(a) for a in ranked]
    cfg, top1 = self.cfg, ranked[0]
    k, sim = self.localiser.localise(frame, self.depth if self.cfg.odometry else None)
    j = int(subgoal_index)
    goal_node, last = int(self.subgoal_nodes[j]), j >= len(self.subgoal_nodes) - 1
    v = self.localiser.v
    prior = self.prior(k, v)
    info = {"node": k, "view": v, "similarity": sim, "subgoal_node": goal_node, "prior": prior}
    if cfg.servo and (prior in (LEFT, RIGHT) or top1 in (LEFT, RIGHT)):
      ahead = min(k + cfg.servo_lookahead, len(self.node_x) - 1)
      dx = float(lumen_x(frame, cfg.servo_quantile)[0] - self.node_x[ahead])
      if abs(dx) > cfg.servo_margin:
        prior = RIGHT if dx > 0 else LEFT
        info.update(prior=prior, servo_dx=dx)
    if cfg.heading and top1 in (LEFT, RIGHT):
      owed = int(self.plan_turns[min(k + cfg.heading_lookahead, len(self.node_actions))]) - self.turns
      if abs(owed) >= cfg.heading_margin:
        prior = RIGHT if owed > 0 else LEFT
        info.update(prior=prior, heading_owed=owed)
    top = ranked[: cfg.topk]
    if cfg.oversight:
      if top1 == SWITCH and k < goal_node - cfg.veto_margin:
        alt = prior if prior in top else next(a for a in ranked if a != SWITCH)
        return Decision(alt, "veto", info), {"veto": alt}
      if not last and top1 != SWITCH and (k > goal_node + cfg.resync_margin or (k >= goal_node and SWITCH in top)):
        return Decision(SWITCH, "resync", info), {"resync": SWITCH}
    if top1 == SWITCH:        # a switch oversight let through (or no oversight): the reactive agent's own
      return None, {}
    if self.commit is not None:
      side, self.commit_left = self.commit, self.commit_left - 1
      if self.commit_left <= 0:
        self.commit = None
      # Inside the reactive top-K only, as every prior: the loop is broken by not undoing the plan's bend.
      if top1 == int(OPPOSED[Action(side)]) and side in top:
        return Decision(side, "commit", {**info, "rank": ranked.index(side)}), {"commit": side}
    if cfg.dense_prior and prior != top1:
      if prior in top:
        return Decision(prior, "dense_preop", {**info, "rank": ranked.index(prior)}), {"dense_preop": prior}
      return None, {"dense_preop": prior}
    return None, {}
