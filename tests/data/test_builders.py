"""Dataset builders end to end at a tiny scale: every dataset built in a temp dir and read back pixel-exact,
schema and label rules, the scale knob, a killed build resuming without redoing shards, user recordings, and
clear errors (file and index named) on corrupt shards and malformed recording directories.

One module-scoped build serves most tests: compiles dominate (planner, rollouts, renderer, artifacts), so a
small generation config (4 flights per batch, 32-frame render chunks) keeps every shape compiled once.
"""
import functools
import json
import os

import numpy as np
import pytest

from broncho_jax import actions as A
from broncho_jax import cli
from broncho_jax.formats import episode, recorded
from data_pipeline import build, corpus, generate, schema, tfds_io

SCALE = 0.003
CFG = generate.GenConfig(flights_per_batch=4, max_steps=400, render_chunk=32)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
  import tensorflow_datasets as tfds
  tfds.disable_progress_bar()
  data_dir = str(tmp_path_factory.mktemp("datasets"))
  out = {}
  for name in corpus.TRAINING + corpus.BENCHMARKS:
    result = build.build(name, SCALE, data_dir, seed=0, progress=False, keep_shards=True, cfg=CFG)
    config_dir = os.path.dirname(result["path"])  # <data_dir>/<builder>/<config>/<version>
    builder_name = os.path.basename(os.path.dirname(config_dir))
    out[name] = (result, os.path.join(data_dir, "_shards", builder_name, os.path.basename(config_dir)))
  return data_dir, out


def _shard_episodes(shard_dir: str, family: str) -> list[dict]:
  files = sorted(f for f in os.listdir(shard_dir) if f.endswith(".npz"))
  return [ep for f in files for ep in build.load_shard(os.path.join(shard_dir, f), family)]


def test_scale_knob_reproduces_paper_composition():
  full = corpus.corpus_budgets(1.0)
  assert (full["demos_phantom"], full["explore_phantom"], full["realgoal_phantom"]) == (2865, 8275, 1078)
  assert full["phantom_total"] == corpus.PAPER_PHANTOM_TOTAL == 12218
  assert (full["demos_exvivo"], full["demos_invivo"]) == (5414, 16206)
  assert corpus.corpus_budgets(0.05)["demos_invivo"] == 810
  plan = corpus.shard_plan("demos_exvivo", 1.0)
  assert sum(s.budget for s in plan) == 5414 and len({s.seed for s in plan}) == len(plan)
  assert all(s.tree_seed >= 110 for s in plan)  # 100-102 are the ex vivo evaluation trees
  assert {s.tree_seed for s in corpus.shard_plan("benchmark_invivo_heldout", 3.0)} == {200, 201}
  assert {s.tree_seed for s in corpus.shard_plan("benchmark_phantom_heldout", 1.0)} == {1000}
  assert all(s.tree_seed == 0 for s in corpus.shard_plan("explore_phantom", 1.0))
  family = [s.tree_seed for s in corpus.shard_plan("demos_phantoms_recovery", 1.0)]
  assert family == [s.tree_seed for s in corpus.shard_plan("demos_phantoms", 1.0)] and 1000 not in family
  assert corpus.gen_config("demos_phantoms_recovery").miss_switch == 0.3
  assert corpus.gen_config("demos_phantoms").miss_switch == 0.0
  with pytest.raises(ValueError, match="reserved"):
    generate.demonstrations("exvivo", 5, seed=0, tree_seed=101)
  with pytest.raises(ValueError, match="unknown dataset"):
    corpus.spec("nope")


def test_every_dataset_reads_back_pixel_exact(built):
  _, out = built
  for name, (result, shard_dir) in out.items():
    spec = corpus.spec(name)
    assert result["instances"] == corpus.instances(name, SCALE), name
    source, table = tfds_io.open_step_dataset(result["path"])
    episodes = _shard_episodes(shard_dir, spec.family)
    assert len(source) == result["instances"] == sum(len(ep["action"]) for ep in episodes)
    assert [row["length"] for row in table] == [len(ep["action"]) for ep in episodes]
    image_keys = (("pre", "pre/image"), ("post", "post/image")) if spec.family == "exploration" else (
        ("observation", "observation/image"), ("observation", "observation/goal"))
    i = 0
    for e, ep in enumerate(episodes):
      for t in range(len(ep["action"])):
        rec = source[i]
        for group, field in image_keys:
          sub = "image" if field.endswith("image") else "goal"
          np.testing.assert_array_equal(rec[group][sub], ep[field][t], err_msg=f"{name} record {i}")
        assert rec["action"] == ep["action"][t] and rec["episode_id"] == e and rec["step_index"] == t
        np.testing.assert_array_equal(rec["acceptable"], ep["acceptable"][t])
        assert rec["domain"].decode() == ep["domain"] == spec.domain
        i += 1


def test_labels_follow_the_benchmark_rule(built):
  _, out = built
  for name, (result, shard_dir) in out.items():
    spec = corpus.spec(name)
    for ep in _shard_episodes(shard_dir, spec.family):
      acc, act = ep["acceptable"], ep["action"]
      sizes = acc.sum(1)
      assert sizes.min() >= 1 and sizes.max() <= 4, name
      assert not any(A.has_opposed_pair(m) for m in acc), name
      if spec.family == "exploration":
        moved = ~ep["contact"] & ~ep["limited"]
        assert acc[np.arange(len(act)), act][moved].all()  # a free motion is always toward its post pose
        np.testing.assert_array_equal(ep["pre/image"][1:], ep["post/image"][:-1])
        continue
      assert acc[np.arange(len(act)), act].all(), name  # the expert's action is acceptable
      assert ep["observation/image"].shape[1:] == schema.IMAGE_SHAPE
      assert np.isfinite(ep["observation/pose"]).all()
      np.testing.assert_allclose(np.linalg.norm(ep["observation/pose"][:, 3:], axis=1), 1.0, atol=1e-5)
      if spec.family == "benchmark":
        assert ep["tree_id"] in ("phantom-heldout-s1000", "porcine-s200", "porcine-s201"), ep["tree_id"]
      else:
        assert "1000" not in ep["tree_id"] and ep["tree_id"] not in ("porcine-s100", "porcine-s101", "porcine-s102")


def test_killed_build_resumes_without_redoing_shards(tmp_path, monkeypatch):
  calls = []
  real = build.shard_episodes

  def flaky(spec, shard, cfg):
    calls.append(shard.index)
    if shard.index == 1 and calls.count(1) == 1:
      raise KeyboardInterrupt  # killed while generating the second shard
    return real(spec, shard, cfg)

  monkeypatch.setattr(build, "shard_episodes", flaky)
  kwargs = dict(seed=3, progress=False, shard_instances=4, cfg=CFG)
  with pytest.raises(KeyboardInterrupt):
    build.build("demos_phantom", SCALE, str(tmp_path), **kwargs)
  path = build._dataset_dir(build.builders.Demonstrations, corpus.config_name("demos_phantom", SCALE, 3), str(tmp_path))
  with pytest.raises(FileNotFoundError):
    tfds_io.open_step_dataset(path)  # nothing reads as complete
  result = build.build("demos_phantom", SCALE, str(tmp_path), **kwargs)
  assert calls == [0, 1, 1, 2]  # shard 0 was not generated again
  assert result["instances"] == corpus.instances("demos_phantom", SCALE) and result["episodes"] == 3
  again = build.build("demos_phantom", SCALE, str(tmp_path), **kwargs)
  assert again["reused"] and calls == [0, 1, 1, 2]


def test_corrupt_shard_names_file_and_episode(built, tmp_path):
  _, out = built
  eps = _shard_episodes(out["demos_phantom"][1], "demonstrations")
  bad = dict(eps[0], action=np.full_like(eps[0]["action"], 9))
  path = str(tmp_path / "shard_00000.npz")
  build.save_shard(path, [eps[0], bad])
  with pytest.raises(ValueError, match=r"shard_00000\.npz: episode 1: action outside"):
    build.load_shard(path)
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) // 2)
  with pytest.raises(ValueError, match=r"shard_00000\.npz: unreadable shard"):
    build.load_shard(path)


def test_a_shard_stores_each_goal_view_once_and_gives_every_step_its_own_back(tmp_path):
  # Goals repeat in runs (a subgoal's view holds for many steps) and may come back later (a relabel returns
  # to an earlier subgoal): stored once each, in first-seen order, every step must still load its own view.
  rng = np.random.default_rng(3)
  views = rng.integers(0, 256, (4, 64, 85, 3), dtype=np.uint8)
  which = np.asarray([2, 2, 0, 0, 0, 3, 2, 1, 1, 3])
  ep = episode.make_episode(rng.integers(0, 256, (10, 64, 85, 3), dtype=np.uint8), views[which],
                            np.zeros(10, np.int64))
  path = str(tmp_path / "shard_00000.npz")
  build.save_shard(path, [ep])
  with np.load(path, allow_pickle=False) as z:
    stored = z["e00000/observation/goal#unique"]
  np.testing.assert_array_equal(stored, views[[2, 0, 3, 1]])
  (back,) = build.load_shard(path)
  np.testing.assert_array_equal(back["observation/goal"], views[which])
  np.testing.assert_array_equal(back["observation/image"], ep["observation/image"])


def test_user_recordings_become_the_same_dataset(built, tmp_path):
  data_dir, out = built
  eps = _shard_episodes(out["demos_invivo"][1], "demonstrations")[:1] + \
      _shard_episodes(out["realgoal_phantom"][1], "demonstrations")[:1]
  root = tmp_path / "session_a"
  for k, ep in enumerate(eps):
    recorded.write_episode(str(root), f"ep{k:03d}", ep)
  with recorded.EpisodeWriter(str(root), "ep999", domain="phantom", target="RB1") as w:  # a camera-size frame
    big = np.full((392, 392, 3), 120, np.uint8)
    w.add_step(big, big, "forward")
    w.add_step(big, big, A.Action.LEFT, acceptable=["left", "forward"], time_s=3.0)
  result = build.build("user", source=str(root), data_dir=data_dir, progress=False)
  source, table = tfds_io.open_step_dataset(result["path"])
  assert [r["length"] for r in table] == [len(eps[0]["action"]), len(eps[1]["action"]), 2]
  i = 0
  for ep in eps:
    for t in range(len(ep["action"])):
      rec = source[i]
      np.testing.assert_array_equal(rec["observation"]["image"], ep["observation/image"][t])
      np.testing.assert_array_equal(rec["observation"]["goal"], ep["observation/goal"][t])
      np.testing.assert_array_equal(rec["observation"]["pose"], ep["observation/pose"][t])
      assert rec["executed_action"] == ep["executed_action"][t] and rec["subgoal_index"] == ep["subgoal_index"][t]
      i += 1
  last = source[i + 1]
  assert last["observation"]["image"].shape == schema.IMAGE_SHAPE and (last["observation"]["image"] == 120).all()
  assert list(np.flatnonzero(last["acceptable"])) == [A.Action.FORWARD, A.Action.LEFT]
  assert np.isnan(last["observation"]["pose"]).all() and last["generation"] == -1


def _one_step_recording(root) -> str:
  with recorded.EpisodeWriter(str(root), "ep000", domain="phantom") as w:
    img = np.zeros((64, 85, 3), np.uint8)
    for _ in range(3):
      w.add_step(img, img, "forward")
  return os.path.join(str(root), "ep000")


def _edit_line(path: str, line: int, **changes) -> None:
  with open(path) as f:
    lines = f.read().splitlines()
  step = json.loads(lines[line])
  step.update(changes)
  lines[line] = json.dumps(step)
  with open(path, "w") as f:
    f.write("\n".join(lines) + "\n")


@pytest.mark.parametrize("case, message", [
    ("action", r"steps\.jsonl line 2 \(step 1\): .*unknown action name 'sideways'"),
    ("opposed", r"steps\.jsonl line 3 \(step 2\): acceptable set .* accepts both forward and backward"),
    ("frame", r"frames/000001\.png \(step 1\): image file is missing"),
    ("episode", r"episode\.json: missing: the episode was never closed"),
    ("count", r"steps\.jsonl: 2 steps, but episode\.json says 3"),
])
def test_malformed_recording_names_file_and_step(tmp_path, case, message):
  ep_dir = _one_step_recording(tmp_path / "rec")
  steps = os.path.join(ep_dir, recorded.STEPS_FILE)
  if case == "action":
    _edit_line(steps, 1, action="sideways")
  elif case == "opposed":
    _edit_line(steps, 2, acceptable=["forward", "backward"])
  elif case == "frame":
    os.remove(os.path.join(ep_dir, "frames", "000001.png"))
  elif case == "episode":
    os.remove(os.path.join(ep_dir, recorded.EPISODE_FILE))
  else:
    with open(steps) as f:
      lines = f.read().splitlines()
    with open(steps, "w") as f:
      f.write("\n".join(lines[:2]) + "\n")
  with pytest.raises(ValueError, match=message):
    build.build_user(str(tmp_path / "rec"), str(tmp_path / "out"))


def _edit_step(ep_dir: str, line: int, **changes) -> None:
  _edit_line(os.path.join(ep_dir, recorded.STEPS_FILE), line, **changes)


def _write_file(path: str, data: bytes, mode: str = "wb") -> None:
  with open(path, mode) as f:
    f.write(data)


def _edit_meta(ep_dir: str, **changes) -> None:
  path = os.path.join(ep_dir, recorded.EPISODE_FILE)
  with open(path) as f:
    meta = json.load(f)
  meta.update(changes)
  with open(path, "w") as f:
    json.dump(meta, f)


def _replace_line(path: str, line: int, text: str) -> None:
  with open(path) as f:
    lines = f.read().splitlines()
  lines[line] = text
  with open(path, "w") as f:
    f.write("\n".join(lines) + "\n")


def _outside_png(ep_dir: str) -> str:
  """A readable PNG next to the recording root: outside the episode directory."""
  path = os.path.join(os.path.dirname(os.path.dirname(ep_dir)), "outside.png")
  recorded._write_png(path, np.full((64, 85, 3), 7, np.uint8))
  return path


def _symlinked_frame(ep_dir: str) -> None:
  os.symlink(_outside_png(ep_dir), os.path.join(ep_dir, "frames", "link.png"))
  _edit_line(os.path.join(ep_dir, recorded.STEPS_FILE), 1, image="frames/link.png")


_LINE2 = r"steps\.jsonl line 2 \(step 1\): "
# Hostile or mistyped fields: each must be a ValueError naming the file and the field (none may be accepted by
# truthiness or int() coercion, read a file outside the episode, or escape as TypeError/RecursionError/...).
HOSTILE_RECORDINGS = {
    "contact string": (lambda d: _edit_step(d, 1, contact="false"), _LINE2 + "'contact' must be true or false"),
    "contact int": (lambda d: _edit_step(d, 1, contact=1), _LINE2 + "'contact' must be true or false"),
    "num_steps bool": (lambda d: _edit_meta(d, num_steps=True), r"episode\.json: 'num_steps' must be a positive"),
    "version bool": (lambda d: _edit_meta(d, version=True), r"episode\.json: 'version'"),
    "trajectory_id empty": (lambda d: _edit_meta(d, trajectory_id=""), r"episode\.json: 'trajectory_id'"),
    "extra list": (lambda d: _edit_meta(d, extra=[1]), r"episode\.json: 'extra' must be a JSON object"),
    "deep episode.json": (lambda d: _write_file(os.path.join(d, recorded.EPISODE_FILE), b"[" * 100_000),
                          r"episode\.json: not valid JSON"),
    "t bool": (lambda d: _edit_step(d, 1, t=True), _LINE2 + "'t': step index True"),
    "t float": (lambda d: _edit_step(d, 1, t=1.0), _LINE2 + "'t': step index 1.0"),
    "image traversal": (lambda d: _edit_step(d, 1, image=os.path.relpath(_outside_png(d), d)),
                        _LINE2 + "'image' path .* resolves outside the episode directory"),
    "image absolute": (lambda d: _edit_step(d, 1, image=_outside_png(d)), _LINE2 + "'image' is an absolute path"),
    "goal absolute": (lambda d: _edit_step(d, 2, goal=_outside_png(d)),
                      r"steps\.jsonl line 3 \(step 2\): 'goal' is an absolute path"),
    "image symlink": (_symlinked_frame, _LINE2 + "'image' path 'frames/link.png' resolves outside"),
    "image null": (lambda d: _edit_step(d, 1, image=None), _LINE2 + "'image' must be a non-empty string"),
    "image number": (lambda d: _edit_step(d, 1, image=3), _LINE2 + "'image' must be a non-empty string"),
    "goal list": (lambda d: _edit_step(d, 1, goal=["goals/000000.png"]), _LINE2 + "'goal' must be a non-empty"),
    "executed float": (lambda d: _edit_step(d, 1, executed_action=2.5), _LINE2 + "'executed_action': unknown"),
    "pose object": (lambda d: _edit_step(d, 1, pose={"x": 1}), _LINE2 + "'pose' must be 7 numbers"),
    "pose bools": (lambda d: _edit_step(d, 1, pose=[True] * 7), _LINE2 + "'pose' must be 7 numbers"),
    "pose NaN": (lambda d: _edit_step(d, 1, pose=[float("nan")] * 7), _LINE2 + "'pose' must be finite"),
    "pose past float32": (lambda d: _edit_step(d, 1, pose=[0, 0, 0, 1, 0, 0, 1e300]), _LINE2 + "'pose' must be finite"),
    "subgoal huge": (lambda d: _edit_step(d, 1, subgoal_index=10**30), _LINE2 + "'subgoal_index' must be an integer"),
    "generation below -1": (lambda d: _edit_step(d, 1, generation=-5), _LINE2 + "'generation' must be an integer"),
    "time_s NaN": (lambda d: _edit_step(d, 1, time_s=float("nan")), _LINE2 + "'time_s' must be a finite number"),
    "time_s text": (lambda d: _edit_step(d, 1, time_s="soon"), _LINE2 + "'time_s' must be a finite number"),
    "deep step": (lambda d: _replace_line(os.path.join(d, recorded.STEPS_FILE), 1, "[" * 100_000 + "]" * 100_000),
                  _LINE2 + "not valid JSON"),
    "5000-digit int": (lambda d: _replace_line(os.path.join(d, recorded.STEPS_FILE), 1, '{"t": ' + "9" * 5000 + "}"),
                       _LINE2 + "not valid JSON"),
    "not utf-8": (lambda d: _write_file(os.path.join(d, recorded.STEPS_FILE), b"\xff\xfe\n", "ab"),
                  r"steps\.jsonl: unreadable"),
}


def test_unknown_poses_round_trip_and_the_writer_refuses_what_the_reader_would(tmp_path):
  img = np.zeros((64, 85, 3), np.uint8)
  with recorded.EpisodeWriter(str(tmp_path), "ep000", domain="phantom") as w:
    w.add_step(img, img, "forward", pose=np.full(7, np.nan))  # unknown, as a recording reads back: null
    w.add_step(img, img, "forward", pose=[1, 2, 3, 1, 0, 0, 0], generation=np.int64(2))
    for bad in ({"pose": [np.inf, 0, 0, 1, 0, 0, 0]}, {"generation": -2}, {"subgoal_index": -1},
                {"time_s": float("nan")}):
      with pytest.raises(ValueError, match=next(iter(bad))):
        w.add_step(img, img, "forward", **bad)
  ep = recorded.read_episode(str(tmp_path / "ep000"))
  recorded.write_episode(str(tmp_path / "copy"), "ep000", ep)
  back = recorded.read_episode(str(tmp_path / "copy" / "ep000"))
  assert np.isnan(back["observation/pose"][0]).all()
  np.testing.assert_array_equal(back["observation/pose"][1], [1, 2, 3, 1, 0, 0, 0])
  assert list(back["generation"]) == [-1, 2]


@pytest.mark.parametrize("case", sorted(HOSTILE_RECORDINGS))
def test_hostile_recording_fields_name_file_and_field(tmp_path, case):
  mutate, message = HOSTILE_RECORDINGS[case]
  ep_dir = _one_step_recording(tmp_path / "rec")
  mutate(ep_dir)
  with pytest.raises(ValueError, match=message):
    build.build_user(str(tmp_path / "rec"), str(tmp_path / "out"))


def test_cli_data_build_prints_json(built, capsys, monkeypatch):
  data_dir, out = built
  # The fixture built with the small CFG; a dataset is reused only under the config it was built with.
  monkeypatch.setattr(build, "build", functools.partial(build.build, cfg=CFG))
  assert cli.main(["data", "build", "--dataset", "demos_exvivo", "--scale", str(SCALE), "--data-dir", data_dir,
                   "--no-progress"]) == 0
  result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert result["reused"] and result["path"] == out["demos_exvivo"][0]["path"]
  assert result["instances"] == corpus.instances("demos_exvivo", SCALE) and result["episodes"] >= 1


def _stamped_episodes(stamp: list[int]):
  """A stand-in generator: one schema episode per shard whose frames carry `stamp[0]`, so a test can tell a
  reused dataset from a regenerated one without flying (and compiling) the simulator."""
  def shard_episodes(spec, shard, cfg):
    t = shard.budget
    first, last = np.zeros(t, bool), np.zeros(t, bool)
    first[0], last[-1] = True, True
    acc = np.zeros((t, A.NUM_ACTIONS), bool)
    acc[:, A.Action.FORWARD] = True
    img = np.full((t,) + schema.IMAGE_SHAPE, stamp[0], np.uint8)
    yield {"observation/image": img, "observation/goal": img, "observation/pose": np.zeros((t, 7), np.float32),
           "action": np.zeros(t, np.int64), "executed_action": np.zeros(t, np.int64), "acceptable": acc,
           "is_first": first, "is_last": last, "generation": np.zeros(t, np.int64),
           "subgoal_index": np.zeros(t, np.int64), "contact": np.zeros(t, bool), "domain": spec.domain,
           "tree_id": "t", "target": "RB1", "trajectory_id": f"stamp{stamp[0]}/{shard.index}", "source": "test"}
  return shard_episodes


def test_dataset_of_another_generator_is_refused_until_rebuilt(tmp_path, monkeypatch, capsys):
  stamp = [1]
  monkeypatch.setattr(build, "shard_episodes", _stamped_episodes(stamp))
  data_dir = str(tmp_path)
  first = build.build("demos_phantom", SCALE, data_dir, progress=False, cfg=CFG)
  meta_file = os.path.join(first["path"], "metadata.json")
  with open(meta_file) as f:
    meta = json.load(f)
  assert meta["generator_version"] == build.GENERATOR_VERSION
  assert meta["config_hash"] == build.config_hash(corpus.gen_config("demos_phantom", CFG))
  stamp[0] = 2
  assert build.build("demos_phantom", SCALE, data_dir, progress=False, cfg=CFG)["reused"]  # a match: reused

  def stored(**changes):
    with open(meta_file, "w") as f:
      json.dump({**meta, **changes}, f)

  for changes in ({"generator_version": "2"}, {"config_hash": "0123456789ab"}, {"config_hash": None}):
    stored(**changes)
    with pytest.raises(ValueError, match=r"built by another generator or config: .*--rebuild") as err:
      build.build("demos_phantom", SCALE, data_dir, progress=False, cfg=CFG)
    assert first["path"] in str(err.value) and next(iter(changes)) in str(err.value)
  stored()
  # Another generator config (what a changed default or another caller's settings are) is refused too.
  with pytest.raises(ValueError, match="config_hash.*--rebuild"):
    build.build("demos_phantom", SCALE, data_dir, progress=False, cfg=generate.GenConfig())
  stored(generator_version="2")
  with pytest.raises(ValueError, match="--rebuild"):
    cli.main(["data", "build", "--dataset", "demos_phantom", "--scale", str(SCALE), "--data-dir", data_dir,
              "--no-progress"])
  assert cli.main(["data", "build", "--dataset", "demos_phantom", "--scale", str(SCALE), "--data-dir", data_dir,
                   "--no-progress", "--rebuild"]) == 0
  result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert not result["reused"] and result["path"] == first["path"]
  with open(meta_file) as f:
    rebuilt = json.load(f)
  assert rebuilt["generator_version"] == build.GENERATOR_VERSION
  assert rebuilt["config_hash"] == build.config_hash(corpus.gen_config("demos_phantom"))  # the CLI's config
  source, _ = tfds_io.open_step_dataset(result["path"])
  assert (source[0]["observation"]["image"] == 2).all()  # regenerated, not the first build's frames
  again = build.build("demos_phantom", SCALE, data_dir, progress=False, rebuild=True)
  assert not again["reused"]
