"""The decision benchmark the critic exists for: held-out states where two candidate actions differ in
acceptability, drawn where a choice matters.

Why a new set rather than the offline benchmark's pairs: there, forward is acceptable in ~90% of states, so
"always forward" scores 0.90 and a critic that learnt the prior looks good. Here every decision is a pair
(forward, another motion) with exactly one of the two acceptable to the expert oracle (`sim/oracle.py`
`expert_decision`, wall-aware), and the pairs where forward is the acceptable one and those where it is not
are drawn in equal numbers: always-forward scores exactly 0.5 by construction, as does a coin.

States come from perturbed expert flights (random bursts of motions, after which the oracle recovers) in the
held-out phantom (human tree seed 1000, `constants.HELDOUT_PHANTOM_SEED`; no training set contains it), and
only states in at least one of three places count:
  bifurcation  -- within `bifurcation_steps` steps before or after the tip crosses into another branch;
  near_wall    -- a forward step would end inside the oracle's wall margin (`oracle.wall_guard`);
  after_error  -- within two steps after a perturbation (a random motion the expert did not choose).
Each decision carries the rendered history of real-style frames (the runtime pads a short history with its
oldest frame) and the current subgoal's virtual view, so a critic and a reactive agent see what they would
see in flight. The candidate order is shuffled (seeded): a critic that always picks the first (e.g. ties of
an untrained model) scores about 0.5, not 1 or 0.
"""
from __future__ import annotations

import dataclasses
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.actions import MOTION_ACTIONS, Action
from broncho_jax.constants import HELDOUT_PHANTOM_SEED
from broncho_jax.sim import airway_gen, env as env_lib, expert_flights, oracle as oracle_lib, render

CATEGORIES = ("bifurcation", "near_wall", "after_error")
_FWD = int(Action.FORWARD)
_OTHERS = np.asarray([int(a) for a in MOTION_ACTIONS if a != Action.FORWARD], np.int32)


@dataclasses.dataclass
class DecisionSet:
  history: np.ndarray        # (N, P+1, H, W, 3) uint8 real-style frames, oldest first
  goal: np.ndarray           # (N, H, W, 3) uint8 virtual view of the current subgoal
  candidates: np.ndarray     # (N, 2) int32 first actions of the two candidates
  good: np.ndarray           # (N,) int32 column of the acceptable candidate
  acceptable: np.ndarray     # (N, 7) bool oracle's set at the state
  categories: np.ndarray     # (N, 3) bool membership in CATEGORIES
  source: dict               # tree seed, targets, flight seed, epsilon
  position: np.ndarray | None = None   # (N, 3) mm: the decision's tip pose (candidates' true futures start here)
  rotation: np.ndarray | None = None   # (N, 3, 3) world_from_camera

  def __len__(self) -> int:
    return len(self.good)

  def forward_good(self) -> np.ndarray:
    return self.candidates[np.arange(len(self)), self.good] == _FWD


def _seed(seed: int, name: str) -> np.random.Generator:
  return np.random.default_rng([int(seed), zlib.crc32(name.encode()) & 0x7FFFFFFF])


def state_categories(rec: dict, clear: np.ndarray, bifurcation_steps: int = 3) -> np.ndarray:
  """(B, T, 3) bool: each flown state's membership in CATEGORIES (module docstring)."""
  valid, branch, pert = rec["valid"], rec["branch"], rec["perturbed"]
  b, t = valid.shape
  crossing = np.zeros((b, t), bool)
  crossing[:, 1:] = branch[:, 1:] != branch[:, :-1]          # step i entered another branch
  near = np.zeros((b, t), bool)
  for d in range(-bifurcation_steps, bifurcation_steps + 1):   # dilate the crossings in time
    shifted = np.roll(crossing, d, axis=1)
    if d > 0:
      shifted[:, :d] = False
    elif d < 0:
      shifted[:, d:] = False
    near |= shifted
  after = np.zeros((b, t), bool)
  after[:, 1:] |= pert[:, :-1]
  after[:, 2:] |= pert[:, :-2]
  cats = np.stack([near, ~clear, after & ~pert], axis=-1)      # a perturbed step itself is the error, not after
  return cats & valid[..., None]


def eligible_pairs(acceptable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(forward is the good candidate, a pair exists) per state: forward acceptable with an unacceptable motion
  beside it, or forward unacceptable with an acceptable motion."""
  fwd = acceptable[..., _FWD]
  others = acceptable[..., _OTHERS]
  return fwd, np.where(fwd, ~others.all(-1), others.any(-1))


@dataclasses.dataclass
class HeldoutFlights:
  """Perturbed expert flights in the held-out phantom, with each state's categories: the one flown source of
  the decision set and of the world model's action windows (eval/rollout_quality.py)."""
  env: env_lib.BronchoEnv
  targets: tuple[str, ...]
  records: dict                # FlightSet.records, each (B, T, ...)
  categories: np.ndarray       # (B, T, 3) bool
  source: dict


def fly_heldout(*, seed: int = 0, tree_seed: int = HELDOUT_PHANTOM_SEED, targets=None, epsilon: float = 0.15,
                max_steps: int = 600, cfg: env_lib.EnvConfig = env_lib.EnvConfig()) -> HeldoutFlights:
  tree = airway_gen.heldout_phantom(tree_seed)
  targets = tuple(targets or airway_gen.DEFAULT_PHANTOM_TARGETS)
  cfg = dataclasses.replace(cfg, max_steps=int(max_steps))
  env = env_lib.BronchoEnv(tree, cfg)
  plans = [env.plan_for(t) for t in targets]
  flights = expert_flights.fly_expert(tree, targets, cfg, epsilon=epsilon, seed=seed, plans=plans)
  rec = flights.records
  pos, rot = rec["position"], rec["rotation"]
  guard = jax.jit(jax.vmap(lambda p, r: oracle_lib.wall_guard(flights.scene, p, r, cfg.oracle)[0]))
  clear = np.asarray(guard(jnp.asarray(pos.reshape(-1, 3)), jnp.asarray(rot.reshape(-1, 3, 3)))).reshape(pos.shape[:2])
  return HeldoutFlights(env=env, targets=targets, records=rec, categories=state_categories(rec, clear),
                        source={"tree_seed": int(tree_seed), "targets": list(targets), "flight_seed": int(seed),
                                "epsilon": float(epsilon), "max_steps": int(max_steps)})


def draw_decisions(flown: HeldoutFlights, n: int, *, seed: int = 0, history: int = 0) -> DecisionSet:
  """n decisions (n // 2 with forward acceptable, as many without), seeded, from the held-out flights.

  `history` P: frames before the current one to render (0 for a critic with one context frame).
  """
  if n < 2 or n % 2:
    raise ValueError(f"n must be even and >= 2 (half with forward acceptable, half without), got {n}")
  env, targets, rec, cats = flown.env, flown.targets, flown.records, flown.categories
  pos, rot = rec["position"], rec["rotation"]
  fwd_good, has_pair = eligible_pairs(rec["acceptable"])
  where = cats.any(-1) & has_pair
  rng = _seed(seed, "decision_set")
  chosen = []
  for want in (True, False):
    pool = np.argwhere(where & (fwd_good == want))
    if len(pool) < n // 2:
      raise ValueError(f"only {len(pool)} eligible states with forward {'acceptable' if want else 'unacceptable'}"
                       f" (need {n // 2}): fly more targets or steps")
    chosen.append(pool[rng.choice(len(pool), n // 2, replace=False)])
  idx = np.concatenate(chosen)
  bi, ti = idx[:, 0], idx[:, 1]
  acc = rec["acceptable"][bi, ti]
  cands, good = [], []
  for a in acc:
    pick = _OTHERS[~a[_OTHERS]] if a[_FWD] else _OTHERS[a[_OTHERS]]
    other = int(rng.choice(pick))
    pair = [_FWD, other]
    g = 0 if a[_FWD] else 1
    if rng.random() < 0.5:   # shuffled order: position carries no information
      pair, g = pair[::-1], 1 - g
    cands.append(pair)
    good.append(g)
  # History rows t-P..t of each decision's flight, clipped at the episode start (the runtime's padding).
  steps = np.maximum(ti[:, None] + np.arange(-history, 1)[None], 0)
  hp, hr = pos[bi[:, None], steps].reshape(-1, 3), rot[bi[:, None], steps].reshape(-1, 3, 3)
  frames = render_poses(env, hp, hr, seed).reshape((len(idx), history + 1) + env_frame_shape(env.cfg))
  goals = np.stack([env.subgoal_views(targets[b])[int(rec["subgoal"][b, t])] for b, t in zip(bi, ti)])
  return DecisionSet(history=frames, goal=goals, candidates=np.asarray(cands, np.int32),
                     good=np.asarray(good, np.int32), acceptable=acc, categories=cats[bi, ti],
                     source=dict(flown.source, decision_seed=int(seed)), position=pos[bi, ti], rotation=rot[bi, ti])


def env_frame_shape(cfg: env_lib.EnvConfig) -> tuple[int, int, int]:
  return (int(cfg.render.height), int(cfg.render.width), 3)


def render_poses(env: env_lib.BronchoEnv, positions: np.ndarray, rotations: np.ndarray, seed: int,
            batch: int = 64, style: str = "real") -> np.ndarray:
  """Frames of poses (real style, or the subgoals' virtual style), in fixed-size batches (one compile), keys
  folded from the seed."""
  base = jax.random.fold_in(jax.random.key(int(seed)), zlib.crc32(b"decision_frames") & 0x7FFFFFFF)
  keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(len(positions)))
  params = env.appearance if style == "real" else env.virtual_appearance
  return render.render_chunked(env.scene, positions, rotations, params, keys, None, env.carina,
                               chunk=batch, cfg=env.cfg.render, style=style)


# ------------------------------------------------------------------------------------------ scoring
def accuracy(ds: DecisionSet, picks: np.ndarray) -> dict:
  """Fraction of decisions where `picks` (N,) (column 0/1) is the acceptable candidate, overall and by
  category and by whether forward was the good one."""
  picks = np.asarray(picks).reshape(-1)
  if picks.shape != (len(ds),):
    raise ValueError(f"need {len(ds)} picks, got shape {picks.shape}")
  hit = (picks == ds.good).astype(np.float64)
  fg = ds.forward_good()
  out = {"accuracy": float(hit.mean()), "n": int(len(hit)),
         "forward_good": float(hit[fg].mean()), "forward_bad": float(hit[~fg].mean())}
  for j, name in enumerate(CATEGORIES):
    sel = ds.categories[:, j]
    out[name] = float(hit[sel].mean()) if sel.any() else None
  return out


def always_forward_picks(ds: DecisionSet) -> np.ndarray:
  return np.argmax(ds.candidates == _FWD, axis=1).astype(np.int32)


def category_counts(ds: DecisionSet) -> dict:
  return {name: int(ds.categories[:, j].sum()) for j, name in enumerate(CATEGORIES)}
