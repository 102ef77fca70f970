"""Numpy episodes of every dataset family, generated in batches from the simulated airway world.

Each public function is a generator of episodes in the schema of `schema.py` whose lengths sum to exactly
the instance budget it is given (the last episode is cut short, as a demonstration stopped early):
- `demonstrations(domain, ...)`: expert flights with a virtual subgoal as the goal (phantom, exvivo, invivo).
- `realgoal_demonstrations`: phantom flights whose goal is a real-style frame of the subgoal pose.
- `exploration_triplets`: random exploratory rollouts with wall contacts, as (pre frame, post frame, action).
- `benchmark_pairs`: (real, virtual) pairs on held-out trees, each with its 1-4 acceptable actions.

Batching: one `rollouts.rollout_expert` call flies `flights_per_batch` trajectories; frames are rendered in
fixed chunks and the domain's artifacts are applied per chunk with `jax.vmap(apply_artifacts)`. Every tree's
scene is padded to SCENE_ROWS rows and subgoal arrays to `max_subgoals`, so the planner, the rollouts, the
renderer and the artifacts compile once per process whatever the tree or the budget.

Diversity (the paper: expert demonstrations alone are too narrow): most flights start off-centre and tilted
and the expert recovers; most batches execute epsilon-bursts of random motion with DAgger-style labels
(the label is always the expert's action at the visited state); target order is shuffled per batch.

Seed plan. Trees: phantom = human tree seed 0 (`airway_gen.default_phantom`; the paper had one phantom, so
its diversity comes from the flights, not from other trees); the offline benchmark's separate phantom =
seed 1000, never trained on. Porcine trees: ex vivo evaluation 100-102 (the paper's three lungs), ex vivo
training 110, 111, ... (one new tree per generation shard); in vivo evaluation (benchmark and closed loop)
200-201, in vivo training 202, 203, .... `training_tree_seed` refuses an evaluation seed. Appearance: one
seeded draw per tree (one phantom, one lung, one animal). Draws: a shard's integer seed starts a numpy
Generator (flight choices) and a JAX key that is `fold_in`-ed by stable names for noise and artifacts.
"""
from __future__ import annotations

import dataclasses
import functools
import zlib
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim import airway_gen, appearance as appearance_lib, artifacts, env as env_lib, kinematics
from broncho_jax.sim import oracle, planner, pose as pose_lib, render, rollouts
from broncho_jax.sim.scene import Scene, scene_from_tree
from broncho_jax.sim.tree import AirwayTree
from data_pipeline import relabel, schema

SCENE_ROWS = 512
EVAL_TREE_SEEDS = {"phantom": (airway_gen.HELDOUT_PHANTOM_SEED,), "exvivo": (100, 101, 102), "invivo": (200, 201)}
_TRAIN_TREE_BASE = {"exvivo": 110, "invivo": 202}
# Scene artifacts per domain: (per-episode probability, strength range) of mucus, blood and bubbles.
_ARTIFACTS = {
    "phantom": None,
    "exvivo": ((0.5, (0.3, 1.0)), (0.35, (0.2, 0.6)), (0.3, (0.4, 1.0))),
    "invivo": ((0.4, (0.3, 0.9)), (0.25, (0.1, 0.4)), (0.3, (0.4, 1.0))),
}


@dataclasses.dataclass(frozen=True)
class GenConfig:
  flights_per_batch: int = 16           # trajectories per rollout call (fixed: one compile)
  max_steps: int = 500                  # rollout length; perturbed flights take 150-300 steps
  max_subgoals: int = 96
  render_chunk: int = 64                # frames per renderer call (fixed: one compile)
  centred_share: float = 0.25           # flights from the planned start pose itself
  start_offset_mm: float = 2.5          # ... the others start up to this far off the centreline
  start_tilt_deg: float = 15.0          # ... and tilted up to this much
  clean_batch_share: float = 0.25       # batches flown without perturbations
  epsilon: tuple[float, float] = (0.02, 0.08)
  benchmark_epsilon: float = 0.12       # benchmark states are more varied: more of them off the expert path
  # Chance that a due subgoal switch is executed as a forward step instead (rollouts.rollout_expert): puts
  # overshoot states, labelled switch, into the data. 0 keeps the generator's original output.
  miss_switch: float = 0.0
  # Goal relabelling (relabel.py): the chance per flight of adding its states labelled toward the next subgoal,
  # and how many other targets' plans each flight is also labelled toward. Relabelled instances count in the
  # budget and reuse the flight's frames. 0 keeps the generator's original output.
  relabel_next_goal: float = 0.0
  relabel_other_targets: int = 0
  # Branch-contrast pairs (branch_contrast.py) instead of flights: 1 makes the dataset pairs only.
  branch_pairs: int = 0
  explore_steps: int = 48
  explore_tilt_deg: float = 20.0
  artifact_hold_steps: int = 6          # mucus/bubbles/blood stay put this many steps, then move
  respiration_amplitude: tuple[float, float] = (0.02, 0.05)
  respiration_period_s: tuple[float, float] = (3.2, 5.0)
  env: env_lib.EnvConfig = env_lib.EnvConfig()


def training_tree_seed(domain: str, shard_index: int) -> int:
  """The tree a training shard flies in (the phantom domain: always the one phantom, seed 0)."""
  if domain == "phantom":
    return airway_gen.DEFAULT_PHANTOM_SEED
  seed = _TRAIN_TREE_BASE[domain] + shard_index
  if seed in EVAL_TREE_SEEDS[domain] or seed == airway_gen.HELDOUT_PHANTOM_SEED:
    raise ValueError(f"tree seed {seed} is reserved for {domain} evaluation")
  return seed


def phantom_family_seed(shard_index: int) -> int:
  """Training phantoms of `demos_phantoms`: human trees 1, 2, ... (seed 0 is the phantom itself, 1000 held out)."""
  seed = 1 + shard_index
  return seed + 1 if seed >= airway_gen.HELDOUT_PHANTOM_SEED else seed


def eval_tree_seed(benchmark: str, shard_index: int) -> int:
  seeds = EVAL_TREE_SEEDS[{"phantom_heldout": "phantom", "invivo_heldout": "invivo",
                           "branches_heldout": "phantom"}[benchmark]]
  return seeds[shard_index % len(seeds)]


def _fold(key: jax.Array, name: str) -> jax.Array:
  return jax.random.fold_in(key, zlib.crc32(name.encode()) & 0x7FFFFFFF)


def _split(key: jax.Array, num: int) -> np.ndarray:
  """`num` keys as numpy key data (num, 2) uint32.

  Per-frame keys are sliced and concatenated in numpy: each new array shape would compile a new eager JAX
  op (a new split count costs a quarter of a second on CPU). Splitting to a fixed count per episode also
  makes a frame's key depend only on its episode and step, not on where the budget cut the episode.
  """
  return np.asarray(jax.random.key_data(jax.random.split(key, num)))


# ------------------------------------------------------------------------------------------ worlds
@dataclasses.dataclass
class World:
  """A tree with its padded scene and its plans (one per reachable target), plus cached goal views."""
  tree: AirwayTree
  scene: Scene
  plans: dict[str, planner.Plan]
  carina: np.ndarray
  views: dict = dataclasses.field(default_factory=dict)
  env: env_lib.EnvConfig = env_lib.EnvConfig()   # the config the plans were made with

  def batched_env(self) -> env_lib.BatchedEnv:
    """A `BatchedEnv` of this tree and config that flies these plans instead of planning every target again
    (the padded scene plans exactly as the env's own: tests/sim/test_oracle_env.py checks it)."""
    env = env_lib.BatchedEnv(self.tree, self.env)
    env.single.adopt_plans(self.plans)
    return env


@functools.lru_cache(maxsize=8)
def world(species: str, seed: int, env: env_lib.EnvConfig = env_lib.EnvConfig()) -> World:
  """The tree of a species and seed with every target planned once per process (plans are cheap to reuse)."""
  tree = airway_gen.tree_for(species, seed)
  targets = airway_gen.DEFAULT_PHANTOM_TARGETS if species == "human" else airway_gen.BOYDEN_SEGMENTS
  scene = scene_from_tree(tree, bucket=SCENE_ROWS)
  branches = airway_gen.plan_target_branches(tree, targets)
  plans = {}
  for t in targets:
    try:
      plans[t] = planner.make_plan(tree, scene, t, branches[t], env.plan, env.scope, env.oracle)
    except RuntimeError:  # a segment the oracle cannot reach in this tree: not a target here
      continue
  if not plans:
    raise RuntimeError(f"no target of tree {tree.tree_id} is reachable")
  return World(tree, scene, plans, np.asarray(tree.root.end, np.float32), env=env)


def _species(domain: str) -> str:
  return "human" if domain == "phantom" else "porcine"


# ------------------------------------------------------------------------------------------ rendering
@functools.partial(jax.jit, static_argnames=("flags",))
def _domain_artifacts(images, keys, strengths, flags):
  """Mucus, blood and bubbles (those on in `flags`) at per-frame strengths (N, 3); 0 leaves a frame clean."""
  def one(img, key, s):
    cfg = artifacts.ArtifactConfig(
        mucus=flags[0], blood=flags[1], bubbles=flags[2], mucus_params=artifacts.MucusParams(strength=s[0]),
        blood_params=artifacts.BloodParams(strength=s[1]), bubble_params=artifacts.BubbleParams(strength=s[2]))
    return artifacts.apply_artifacts(img, key, cfg)
  return jax.vmap(one)(images, keys, strengths)


def render_uint8(w: World, positions, rotations, params, keys, *, style: str, chunk: int, breath=None,
                 scene_fx=None) -> np.ndarray:
  """uint8 frames (N, H, W, 3) rendered in fixed-size chunks.

  `keys` (N, 2) uint32 key data (sensor noise); `breath` (N,) airway scale about the carina (None: at rest);
  `scene_fx` = (flags, key data (N, 2), strengths (N, 3)) for the domain's scene artifacts.
  """
  post = None
  if scene_fx is not None:
    flags, fx_keys, strengths = scene_fx
    post = lambda img, idx: _domain_artifacts(img, jax.random.wrap_key_data(fx_keys[idx]),
                                              jnp.asarray(strengths[idx]), flags)
  return render.render_chunked(w.scene, positions, rotations, params, jax.random.wrap_key_data(np.asarray(keys)),
                               breath, w.carina, chunk=chunk, style=style, post=post)


def _goal_views(w: World, plan: planner.Plan, style: str, params, seed: int, chunk: int) -> np.ndarray:
  """The views of every subgoal of a plan: virtual (CT-like, the paper's targets) or real-style (noise seeded)."""
  cache_key = (plan.target, style, None if style == "virtual" else seed)  # virtual views are noise-free
  if cache_key not in w.views:
    keys = _split(_fold(jax.random.key(seed), f"goals/{plan.target}"), max(plan.num_subgoals, 128))
    keys = keys[:plan.num_subgoals]
    w.views[cache_key] = render_uint8(w, plan.subgoal_positions, plan.subgoal_rotations, params, keys,
                                      style=style, chunk=chunk)
  return w.views[cache_key]


def _poses(positions, rotations) -> np.ndarray:
  quats = np.stack([pose_lib.quat_from_matrix(r) for r in rotations])
  return np.concatenate([positions, quats], axis=1).astype(np.float32)


def _first_last(t: int) -> tuple[np.ndarray, np.ndarray]:
  first, last = np.zeros(t, bool), np.zeros(t, bool)
  first[0], last[-1] = True, True
  return first, last


class _Perception:
  """Per-episode draws of what the camera sees beyond geometry: respiration and scene artifacts."""

  def __init__(self, domain: str, cfg: GenConfig, rng: np.random.Generator):
    self.domain, self.cfg, self.rng = domain, cfg, rng
    self.spec = _ARTIFACTS[domain]
    # All three stay compiled in for a domain that has any: an absent artifact is strength 0 in that episode,
    # so episodes with and without mucus share one compiled function.
    self.flags = None if self.spec is None else (True, True, True)

  def breath(self, t: int) -> np.ndarray:
    if self.domain != "invivo":
      return np.ones(t, np.float32)
    amp, period = self.rng.uniform(*self.cfg.respiration_amplitude), self.rng.uniform(*self.cfg.respiration_period_s)
    clock = np.arange(t) * self.cfg.env.seconds_per_step
    return (1.0 + amp * np.sin(2 * np.pi * clock / period + self.rng.uniform(0, 2 * np.pi))).astype(np.float32)

  def strengths(self, t: int) -> np.ndarray:
    s = np.zeros((t, 3), np.float32)
    for i, (p, (lo, hi)) in enumerate(self.spec or ()):
      if self.rng.random() < p:
        s[:, i] = self.rng.uniform(lo, hi)
    return s

  def keys(self, ep_key: jax.Array, t: int) -> np.ndarray:
    hold = self.cfg.artifact_hold_steps
    return _split(_fold(ep_key, "artifacts"), self.cfg.max_steps)[np.arange(t) // hold]


# ------------------------------------------------------------------------------------------ expert flights
def _fly_batch(w: World, rng: np.random.Generator, key: jax.Array, cfg: GenConfig, epsilon: float | None):
  """Fly `flights_per_batch` perturbed expert trajectories; returns the finished ones (valid steps only)."""
  names, b = list(w.plans), cfg.flights_per_batch
  order = np.concatenate([rng.permutation(len(names)) for _ in range(-(-b // len(names)))])[:b]
  plans = [w.plans[names[i]] for i in order]
  moved = (rng.random(b) >= cfg.centred_share)[:, None]
  offsets = rng.uniform(-1, 1, (b, 2)) * cfg.start_offset_mm * moved
  tilts = rng.uniform(-1, 1, (b, 2)) * cfg.start_tilt_deg * moved
  if epsilon is None:
    epsilon = 0.0 if rng.random() < cfg.clean_batch_share else float(rng.uniform(*cfg.epsilon))
  paths, sub_s, counts, states = env_lib.stack_plans(plans, offsets, tilts)
  j_pad = max(cfg.max_subgoals, -(-sub_s.shape[1] // 32) * 32)
  sub_s = np.pad(np.asarray(sub_s), ((0, 0), (0, j_pad - sub_s.shape[1])), mode="edge")  # numpy: no op compile
  rec, _, done = rollouts.rollout_expert(w.scene, paths, sub_s, counts, states, jax.random.split(key, b),
                                         epsilon, cfg.miss_switch, steps=cfg.max_steps, spec=cfg.env.scope,
                                         ocfg=cfg.env.oracle)
  rec, done = jax.device_get(rec), np.asarray(done)
  fields = ("position", "rotation", "action", "executed", "acceptable", "subgoal", "generation", "contact", "branch")
  flights = []
  for i in np.flatnonzero(done):  # an unfinished flight is not an expert demonstration
    v = np.flatnonzero(rec["valid"][i])
    flights.append({"slot": int(i), "plan": plans[i], **{k: np.asarray(rec[k][i][v]) for k in fields}})
  return flights


def _flown_episodes(domain: str, w: World, budget: int, seed: int, cfg: GenConfig, *, source: str,
                    goal_style: str = "virtual", epsilon: float | None = None,
                    check_sets: bool = False) -> Iterator[dict[str, Any]]:
  rng, base = np.random.default_rng(seed), jax.random.key(seed)
  app = appearance_lib.appearance_for_domain(domain, w.tree.seed)
  goal_params = appearance_lib.virtual_appearance() if goal_style == "virtual" else app
  perception = _Perception(domain, cfg, rng)
  remaining, batch = budget, 0
  while remaining > 0:
    if batch > 50:
      raise RuntimeError(f"{w.tree.tree_id}: the expert keeps failing to finish its flights")
    flights = _fly_batch(w, rng, _fold(base, f"fly{batch}"), cfg, epsilon)
    chosen = []
    for f in flights:
      if remaining == 0:
        break
      take = min(len(f["action"]), remaining)
      ep_key = _fold(base, f"episode{batch}-{f['slot']}")
      remaining -= take
      segments = []
      if cfg.relabel_next_goal > 0 or cfg.relabel_other_targets > 0:
        for seg in relabel.flight_relabels(w.plans, f, take, rng, next_goal=cfg.relabel_next_goal,
                                           other_targets=cfg.relabel_other_targets, pad_to=cfg.max_steps,
                                           ocfg=cfg.env.oracle, scene=w.scene):
          n = min(len(seg["action"]), remaining)
          if n > 0:
            segments.append((seg, n))
            remaining -= n
      chosen.append((f, take, ep_key, perception.breath(take), perception.strengths(take), segments))
    if not chosen:
      batch += 1
      continue
    pos = np.concatenate([f["position"][:t] for f, t, *_ in chosen])
    rot = np.concatenate([f["rotation"][:t] for f, t, *_ in chosen])
    keys = np.concatenate([_split(k, cfg.max_steps)[:t] for f, t, k, *_ in chosen])
    breath = np.concatenate([c[3] for c in chosen])
    fx = None
    if perception.flags is not None:
      fx = (perception.flags, np.concatenate([perception.keys(c[2], c[1]) for c in chosen]),
            np.concatenate([c[4] for c in chosen]))
    frames = render_uint8(w, pos, rot, app, keys, style="real", chunk=cfg.render_chunk, breath=breath,
                          scene_fx=fx)
    start = 0
    for f, t, *_, segs in chosen:
      goals = _goal_views(w, f["plan"], goal_style, goal_params, seed, cfg.render_chunk)
      ep = _flight_episode(f, t, frames[start:start + t], goals, domain=domain, tree_id=w.tree.tree_id,
                           trajectory_id=f"{source}/{w.tree.tree_id}/{f['plan'].target}/{seed}-{batch}-{f['slot']}",
                           source=source)
      if check_sets:
        schema.check_acceptable_sets(ep["acceptable"], ep["trajectory_id"])
      yield ep
      for seg, n in segs:
        views = _goal_views(w, seg["plan"], goal_style, goal_params, seed, cfg.render_chunk)
        a = start + seg["start"]
        # The copy shows the flight's own frames: it splits with its parent (sources.split_key), never across.
        yield _flight_episode(seg, n, frames[a:a + n], views, domain=domain, tree_id=w.tree.tree_id,
                              trajectory_id=f"{ep['trajectory_id']}/relabel-{seg['kind']}",
                              source="expert_relabel", parent_trajectory=ep["trajectory_id"])
      start += t
    batch += 1


def _flight_episode(f: dict, t: int, frames: np.ndarray, goals: np.ndarray, **meta) -> dict[str, Any]:
  first, last = _first_last(t)
  sub = f["subgoal"][:t].astype(np.int64)
  return {
      "observation/image": frames, "observation/goal": goals[sub],
      "observation/pose": _poses(f["position"][:t], f["rotation"][:t]),
      "action": f["action"][:t].astype(np.int64), "executed_action": f["executed"][:t].astype(np.int64),
      "acceptable": f["acceptable"][:t].astype(bool), "is_first": first, "is_last": last,
      "generation": f["generation"][:t].astype(np.int64), "subgoal_index": sub,
      "contact": f["contact"][:t].astype(bool), "target": f["plan"].target, **meta,
  }


def demonstrations(domain: str, budget: int, *, seed: int, tree_seed: int | None = None,
                   cfg: GenConfig = GenConfig()) -> Iterator[dict[str, Any]]:
  """Expert demonstrations toward virtual subgoals in one tree of a domain (phantom, exvivo, invivo)."""
  tree_seed = training_tree_seed(domain, 0) if tree_seed is None else tree_seed
  if tree_seed in EVAL_TREE_SEEDS.get(domain, ()):
    raise ValueError(f"tree seed {tree_seed} is reserved for {domain} evaluation")
  # Checked now, not at the first next(): the generator below starts lazily.
  return _flown_episodes(domain, world(_species(domain), tree_seed, cfg.env), budget, seed, cfg,
                         source="expert_demo")


def realgoal_demonstrations(budget: int, *, seed: int, cfg: GenConfig = GenConfig()) -> Iterator[dict[str, Any]]:
  """Phantom demonstrations whose goal is a real-style frame of the subgoal pose (the paper's real-goal set)."""
  w = world("human", airway_gen.DEFAULT_PHANTOM_SEED, cfg.env)
  return _flown_episodes("phantom", w, budget, seed, cfg, source="realgoal", goal_style="real")


def benchmark_pairs(benchmark: str, budget: int, *, seed: int, tree_seed: int | None = None,
                    cfg: GenConfig = GenConfig()) -> Iterator[dict[str, Any]]:
  """(real, virtual) pairs on a held-out tree ("phantom_heldout" or "invivo_heldout"), 1-4 acceptable actions."""
  domain = {"phantom_heldout": "phantom", "invivo_heldout": "invivo"}[benchmark]
  tree_seed = eval_tree_seed(benchmark, 0) if tree_seed is None else tree_seed
  if tree_seed not in EVAL_TREE_SEEDS[domain]:
    raise ValueError(f"{benchmark}: tree seed {tree_seed} is not one of the evaluation trees {EVAL_TREE_SEEDS[domain]}")
  return _flown_episodes(domain, world(_species(domain), tree_seed, cfg.env), budget, seed, cfg,
                         source="benchmark", epsilon=cfg.benchmark_epsilon, check_sets=True)


# ------------------------------------------------------------------------------------------ exploration
_goal_acceptable = jax.jit(jax.vmap(oracle.pose_goal_acceptable))


def exploration_triplets(budget: int, *, seed: int, cfg: GenConfig = GenConfig()) -> Iterator[dict[str, Any]]:
  """Random exploratory manoeuvres in the phantom, one rollout per episode, as (pre, post, action) triplets.

  Rollouts start at a random subgoal pose of a random target, tilted, so exploration covers the whole tree;
  consecutive triplets share a frame (the post frame of step t is the pre frame of step t+1).
  """
  w = world("human", airway_gen.DEFAULT_PHANTOM_SEED, cfg.env)
  rng, base = np.random.default_rng(seed), jax.random.key(seed)
  app = appearance_lib.appearance_for_domain("phantom", w.tree.seed)
  plans, b, steps = list(w.plans.values()), cfg.flights_per_batch, cfg.explore_steps
  gen_of_branch = np.asarray([br.generation for br in w.tree.branches], np.int64)
  remaining, batch = budget, 0
  while remaining > 0:
    starts, targets = [], []
    for _ in range(b):
      p = plans[rng.integers(len(plans))]
      j = rng.integers(p.num_subgoals)
      tilt = rng.uniform(-1, 1, 2) * cfg.explore_tilt_deg
      rot = p.subgoal_rotations[j] @ pose_lib.rot_y(tilt[0]) @ pose_lib.rot_x(tilt[1])
      starts.append(kinematics.initial_state(p.subgoal_positions[j], rot.astype(np.float32)))
      targets.append(p.target)
    states = jax.tree.map(lambda *xs: jnp.stack(xs), *starts)
    keys = jax.random.split(_fold(base, f"explore{batch}"), b)
    rec = jax.device_get(rollouts.rollout_explore(w.scene, states, keys, steps=steps, spec=cfg.env.scope))
    flat = lambda k, *s: jnp.asarray(rec[k]).reshape(b * steps, *s)  # noqa: E731
    acc = np.asarray(_goal_acceptable(flat("position", 3), flat("rotation", 3, 3), flat("next_position", 3),
                                      flat("next_rotation", 3, 3))).reshape(b, steps, -1)
    chosen = []
    for i in range(b):
      if remaining == 0:
        break
      chosen.append((i, min(steps, remaining), _fold(base, f"rollout{batch}-{i}")))
      remaining -= chosen[-1][1]
    # Frames at the take + 1 poses of each rollout: its pre poses and the last post pose.
    pos = np.concatenate([np.concatenate([rec["position"][i][:t], rec["next_position"][i][t - 1:t]])
                          for i, t, _ in chosen])
    rot = np.concatenate([np.concatenate([rec["rotation"][i][:t], rec["next_rotation"][i][t - 1:t]])
                          for i, t, _ in chosen])
    frame_keys = np.concatenate([_split(k, steps + 1)[:t + 1] for _, t, k in chosen])
    frames = render_uint8(w, pos, rot, app, frame_keys, style="real", chunk=cfg.render_chunk)
    start = 0
    for i, t, _ in chosen:
      f = frames[start:start + t + 1]
      start += t + 1
      first, last = _first_last(t)
      branch = np.clip(rec["branch"][i][:t], 0, len(gen_of_branch) - 1)
      yield {
          "pre/image": f[:-1], "post/image": f[1:],
          "pre/pose": _poses(rec["position"][i][:t], rec["rotation"][i][:t]),
          "post/pose": _poses(rec["next_position"][i][:t], rec["next_rotation"][i][:t]),
          "action": rec["action"][i][:t].astype(np.int64), "acceptable": acc[i][:t].astype(bool),
          "contact": rec["contact"][i][:t].astype(bool), "limited": rec["limited"][i][:t].astype(bool),
          "generation": gen_of_branch[branch], "is_first": first, "is_last": last,
          "domain": "phantom", "tree_id": w.tree.tree_id, "target": targets[i],
          "trajectory_id": f"exploration/{w.tree.tree_id}/{seed}-{batch}-{i}", "source": "exploration",
      }
    batch += 1
