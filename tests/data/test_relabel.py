"""Goal relabelling (data_pipeline/relabel.py): the expert's labels for flown states toward other goals.

- relabelling an unperturbed flight toward its own plan, with the subgoal tracked, gives back the flight's own
  labels and subgoal indices (the tracking is the expert's own switching);
- a segment toward another target lies on that target's route, carries that target's subgoals (never the
  flown ones, but for its first context state) and disagrees with the flown labels where the routes part;
- a next-goal segment is labelled toward the subgoal after the flown one;
- generation with relabelling keeps the budget exact and reuses the flight's frames;
- a built relabel dataset splits every copy to its parent flight's side of train/val (they share frames).
"""
import numpy as np
import pytest

from data_pipeline import build, generate, relabel, sources

CFG = generate.GenConfig(flights_per_batch=4, max_steps=400, render_chunk=32)
TREE = 1   # a training phantom


@pytest.fixture(scope="module")
def flights():
  w = generate.world("human", TREE, CFG.env)
  fl = generate._fly_batch(w, np.random.default_rng(0), generate._fold(generate.jax.random.key(0), "t"), CFG, 0.0)
  assert fl, "the expert finished no flight"
  return w, fl


def test_relabelling_a_flight_toward_its_own_plan_gives_back_its_labels(flights):
  w, fl = flights
  for f in fl:
    take = len(f["action"])
    # With the scene: the flights were labelled with the wall in view (oracle.wall_guard), the relabels too.
    labels = relabel._labels(f["plan"], f, take, np.full(take, -1), CFG.max_steps, CFG.env.oracle, w.scene)
    np.testing.assert_array_equal(labels["goal"], f["subgoal"])
    np.testing.assert_array_equal(labels["action"], f["action"])
    np.testing.assert_array_equal(labels["acceptable"], f["acceptable"])


def test_other_target_segment_follows_the_other_route_and_disagrees_where_routes_part(flights):
  w, fl = flights
  f = fl[0]
  own = f["plan"]
  # A target in the other lung: the routes part at the carina.
  other = next(p for t, p in sorted(w.plans.items()) if t[0] != own.target[0])
  seg = relabel.other_target_segment(f, len(f["action"]), other, CFG.max_steps, CFG.env.oracle)
  assert seg is not None and seg["plan"] is other
  route = set(np.asarray(other.path.branch)[: int(other.path.count)].tolist())   # written out: Plan.route's reference
  start, n = seg["start"], len(seg["action"])
  assert set(np.asarray(f["branch"][start:start + n]).tolist()) <= route
  theirs = other.subgoal_positions[seg["subgoal"]]
  flown = own.subgoal_positions[f["subgoal"][start:start + n]]
  assert (np.linalg.norm(theirs - flown, axis=-1)[1:] > relabel.SAME_SUBGOAL_MM).all()
  assert np.mean(seg["action"] != f["action"][start:start + n]) > 0.3
  # The acceptable sets are the expert's: the label is in its own set, never an opposed pair.
  assert seg["acceptable"][np.arange(n), seg["action"]].all()
  assert not (seg["acceptable"][:, 2] & seg["acceptable"][:, 3]).any()


def test_next_goal_segment_is_labelled_toward_the_following_subgoal(flights):
  _, fl = flights
  f = fl[0]
  seg = relabel.next_goal_segment(f, len(f["action"]), CFG.max_steps, CFG.env.oracle)
  n = len(seg["action"])
  np.testing.assert_array_equal(seg["subgoal"], f["subgoal"][:n] + 1)
  assert (f["subgoal"][:n] < f["plan"].num_subgoals - 1).all()
  # Where the flight switched (its own subgoal reached), the next subgoal is still ahead: no switch there.
  switched = f["action"][:n] == 6
  assert switched.any() and not (seg["action"][switched] == 6).any()


def test_generation_with_relabelling_keeps_the_budget_and_reuses_frames():
  cfg = generate.GenConfig(flights_per_batch=4, max_steps=400, render_chunk=32, relabel_next_goal=1.0,
                           relabel_other_targets=2)
  eps = list(generate.demonstrations("phantom", 300, seed=5, tree_seed=TREE, cfg=cfg))
  assert sum(len(e["action"]) for e in eps) == 300
  flown = {e["trajectory_id"]: e for e in eps if e["source"] == "expert_demo"}
  relabelled = [e for e in eps if e["source"] == "expert_relabel"]
  assert relabelled
  for e in relabelled:
    parent = flown[e["trajectory_id"].rsplit("/relabel-", 1)[0]]
    # Each relabelled frame is one of its flight's frames, in order.
    first = int(np.flatnonzero((parent["observation/image"] == e["observation/image"][0]).all(axis=(1, 2, 3)))[0])
    n = len(e["action"])
    np.testing.assert_array_equal(parent["observation/image"][first:first + n], e["observation/image"])
    assert e["is_first"][0] and e["is_last"][-1]


def test_relabelled_copies_split_with_their_parent_flight(tmp_path):
  """Copies carry their own trajectory id but the flight's very frames: split by their own id, about one in
  five landed on the other side of their parent and put training frames into `val`."""
  # 255 instances: one 256-instance shard (one training phantom), a flight and its copies, then the next flight.
  result = build.build("demos_phantoms_relabel", 0.089, str(tmp_path), progress=False, cfg=CFG)
  table = sources.StepSource(result["path"]).episodes
  copies = [r for r in table if r["source"] == "expert_relabel"]
  assert copies

  def same_side(rows, val_fraction, salt):
    val = {r["episode_id"] for r in sources.split_episodes(rows, "val", val_fraction, salt)}
    train = {r["episode_id"] for r in sources.split_episodes(rows, "train", val_fraction, salt)}
    assert val.isdisjoint(train) and len(val | train) == len(rows)
    by_id = {r["trajectory_id"]: r["episode_id"] for r in rows}
    return [(c["episode_id"] in val) == (by_id[c["trajectory_id"].rsplit("/relabel-", 1)[0]] in val) for c in
            [r for r in rows if r["source"] == "expert_relabel"]]

  for salt in [str(k) for k in range(16)]:
    assert all(same_side(table, 0.5, salt)), salt
  flown = {r["trajectory_id"] for r in table if r["source"] != "expert_relabel"}
  assert all(r["parent_trajectory"] in flown for r in copies)
  # Through the training sources too, on both sides of one split.
  for split in ("train", "val"):
    ids = {r["trajectory_id"] for r in sources.StepSource(result["path"], split=split, val_fraction=0.5,
                                                          split_salt="3").episodes}
    assert all((c["trajectory_id"] in ids) == (c["parent_trajectory"] in ids) for c in copies)
  # A table written before copies carried `parent_trajectory` splits them by their "<parent>/relabel-" id.
  legacy = [{k: v for k, v in r.items() if k != "parent_trajectory"} for r in table]
  for salt in [str(k) for k in range(16)]:
    assert all(same_side(legacy, 0.5, salt)), salt
