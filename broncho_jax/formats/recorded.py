"""The recorded-episode directory format: the writer the runtime's recorder calls, the reader, validation.

One directory per episode under a root; the layout is specified in docs/recorded_format.md. Steps are
appended to `steps.jsonl` as they happen and frames written as PNGs, so a crash loses at most the step in
flight; `episode.json` is written last, atomically, when the episode is closed, and is what marks an
episode as complete. Only numpy, json and OpenCV are imported: the thin runtime imports this module.
Every reading error is a ValueError naming the file, the step (or line) and the field it is about; types are
strict (a JSON bool is not an int, "false" is not a bool) and image paths must stay inside the episode directory.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from typing import Any, Iterator

import cv2
import numpy as np

from broncho_jax import actions as A
from broncho_jax.formats import episode as schema

FORMAT = "broncho-recorded-episode"
VERSION = 1
EPISODE_FILE, STEPS_FILE, FRAMES_DIR, GOALS_DIR = "episode.json", "steps.jsonl", "frames", "goals"
_META_DEFAULTS = {"tree_id": "", "target": "", "source": "recorded"}


def _to_uint8_rgb(image, where: str) -> np.ndarray:
  img = np.asarray(image)
  if img.ndim != 3 or img.shape[-1] != 3:
    raise ValueError(f"{where}: image must be HxWx3 RGB, got shape {img.shape}")
  if img.dtype != np.uint8:
    if not np.issubdtype(img.dtype, np.floating):
      raise ValueError(f"{where}: image must be uint8 or float in [0, 1], got {img.dtype}")
    img = np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
  return np.ascontiguousarray(img)


def _write_png(path: str, image_rgb: np.ndarray) -> None:
  if not cv2.imwrite(path, np.ascontiguousarray(image_rgb[..., ::-1])):  # OpenCV wants BGR
    raise OSError(f"{path}: could not write PNG")


def _acceptable_mask(action: int, acceptable, where: str) -> np.ndarray:
  """The acceptable set as 7 bools (None: the recorded action alone), checked against the labelling rule."""
  try:
    mask = A.acceptable_mask([action] if acceptable is None else acceptable)
  except ValueError as e:
    raise ValueError(f"{where}: acceptable set: {e}") from None
  names = [a.name.lower() for a in A.Action if mask[a]]
  if not mask[action]:
    raise ValueError(f"{where}: acceptable set {names} does not contain the action {A.Action(action).name.lower()}")
  if mask.sum() > 4:
    raise ValueError(f"{where}: acceptable set {names} has more than 4 actions")
  for a, b in A.OPPOSED.items():
    if mask[a] and mask[b]:
      raise ValueError(f"{where}: acceptable set {names} accepts both {a.name.lower()} and {b.name.lower()}")
  return mask


class EpisodeWriter:
  """Writes one episode directory step by step; `close()` (or leaving the `with` block) completes it."""

  def __init__(self, root: str, name: str, *, domain: str, tree_id: str = "", target: str = "",
               trajectory_id: str | None = None, source: str = "recorded", extra: dict | None = None):
    self.path = os.path.join(root, name)
    if os.path.exists(os.path.join(self.path, EPISODE_FILE)) or os.path.exists(os.path.join(self.path, STEPS_FILE)):
      raise FileExistsError(f"{self.path}: an episode is already recorded here")
    if not domain:
      raise ValueError("domain must be a non-empty string")
    os.makedirs(os.path.join(self.path, FRAMES_DIR), exist_ok=True)
    os.makedirs(os.path.join(self.path, GOALS_DIR), exist_ok=True)
    self.meta = {"format": FORMAT, "version": VERSION, "domain": domain, "tree_id": tree_id, "target": target,
                 "trajectory_id": trajectory_id or name, "source": source, "extra": extra or {}}
    self._steps = open(os.path.join(self.path, STEPS_FILE), "w")
    self._goals: dict[bytes, str] = {}  # goal images are written once: most steps share their subgoal's view
    self.num_steps = 0

  def add_step(self, image, goal, action, *, executed_action=None, acceptable=None, pose=None,
               subgoal_index: int = 0, generation: int = -1, contact: bool = False,
               time_s: float | None = None) -> int:
    """Record one step (images HxWx3 RGB, uint8 or float in [0, 1]); returns its index."""
    t = self.num_steps
    where = f"{self.path} step {t}"
    act = int(A.parse_action(action))
    executed = act if executed_action is None else int(A.parse_action(executed_action))
    mask = _acceptable_mask(act, acceptable, where)
    if pose is not None:
      pose = np.asarray(pose, np.float64)
      if pose.shape != (7,):
        raise ValueError(f"{where}: pose must be 7 numbers (position mm, quaternion w x y z)")
      if np.isnan(pose).all():  # an unknown pose (as read back from a recording): the format writes null
        pose = None
      elif not np.isfinite(pose).all():
        raise ValueError(f"{where}: pose must be finite (or None when unknown), got {pose.tolist()}")
    # The reader's ranges, checked here so that the writer never records a step the reader refuses.
    subgoal_index, generation = int(subgoal_index), int(generation)
    if not 0 <= subgoal_index <= _MAX_INT:
      raise ValueError(f"{where}: subgoal_index must be in [0, {_MAX_INT}], got {subgoal_index}")
    if not -1 <= generation <= _MAX_INT:
      raise ValueError(f"{where}: generation must be in [-1, {_MAX_INT}] (-1: unknown), got {generation}")
    if time_s is not None and _finite_float(time_s) is None:
      raise ValueError(f"{where}: time_s must be finite (or None), got {time_s!r}")
    frame = os.path.join(FRAMES_DIR, f"{t:06d}.png")
    _write_png(os.path.join(self.path, frame), _to_uint8_rgb(image, where))
    goal_u8 = _to_uint8_rgb(goal, where)
    digest = hashlib.sha1(goal_u8.tobytes() + str(goal_u8.shape).encode()).digest()
    if digest not in self._goals:
      self._goals[digest] = os.path.join(GOALS_DIR, f"{len(self._goals):06d}.png")
      _write_png(os.path.join(self.path, self._goals[digest]), goal_u8)
    line = {"t": t, "image": frame, "goal": self._goals[digest], "action": A.Action(act).name.lower(),
            "executed_action": A.Action(executed).name.lower(),
            "acceptable": [a.name.lower() for a in A.Action if mask[a]],
            "pose": None if pose is None else [float(v) for v in pose],
            "subgoal_index": subgoal_index, "generation": generation, "contact": bool(contact),
            "time_s": None if time_s is None else float(time_s)}
    self._steps.write(json.dumps(line) + "\n")
    self._steps.flush()
    self.num_steps += 1
    return t

  def discard(self) -> None:
    """Abandons the episode: its directory is removed (e.g. a recording that never got a step)."""
    if not self._steps.closed:
      self._steps.close()
    shutil.rmtree(self.path, ignore_errors=True)

  def close(self) -> str:
    """Completes the episode (writes episode.json atomically); returns its directory."""
    if self._steps.closed:
      return self.path
    self._steps.close()
    if self.num_steps == 0:
      raise ValueError(f"{self.path}: an episode needs at least one step")
    tmp = os.path.join(self.path, EPISODE_FILE + ".tmp")
    with open(tmp, "w") as f:
      json.dump({**self.meta, "num_steps": self.num_steps}, f, indent=1)
    os.replace(tmp, os.path.join(self.path, EPISODE_FILE))
    return self.path

  def __enter__(self) -> "EpisodeWriter":
    return self

  def __exit__(self, exc_type, exc, tb) -> None:
    if exc_type is None:
      self.close()
    else:  # leave it incomplete (no episode.json): readers refuse it rather than train on half an episode
      self._steps.close()


def write_episode(root: str, name: str, ep: dict[str, Any]) -> str:
  """Writes a schema episode (`schema.EPISODE_STEP_FIELDS` + metadata) as a recorded directory."""
  t = schema.validate_episode(ep, where=f"episode {name}")
  writer = EpisodeWriter(root, name, domain=ep["domain"], tree_id=ep["tree_id"], target=ep["target"],
                         trajectory_id=ep["trajectory_id"], source=ep["source"])
  for i in range(t):
    acc = [a for a in A.Action if ep["acceptable"][i][a]]
    writer.add_step(ep["observation/image"][i], ep["observation/goal"][i], int(ep["action"][i]),
                    executed_action=int(ep["executed_action"][i]), acceptable=acc, pose=ep["observation/pose"][i],
                    subgoal_index=int(ep["subgoal_index"][i]), generation=int(ep["generation"][i]),
                    contact=bool(ep["contact"][i]))
  return writer.close()


# ------------------------------------------------------------------------------------------ reading
def _read_image(path: str, where: str) -> np.ndarray:
  if not os.path.exists(path):
    raise ValueError(f"{path} ({where}): image file is missing")
  img = cv2.imread(path, cv2.IMREAD_COLOR)
  if img is None:
    raise ValueError(f"{path} ({where}): not a readable image")
  img = img[..., ::-1]
  if img.shape != schema.IMAGE_SHAPE:  # camera-size frames: resized to the model input like the runtime does
    img = cv2.resize(img, (schema.IMAGE_SHAPE[1], schema.IMAGE_SHAPE[0]), interpolation=cv2.INTER_AREA)
  return np.ascontiguousarray(img)


def _is_int(value) -> bool:
  # JSON true/false arrive as Python bools, which are ints: `true` must not read as 1.
  return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
  return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite_float(value) -> float | None:
  """float(value), or None when it is NaN, infinite or too large for a float (a huge JSON integer)."""
  try:
    f = float(value)
  except OverflowError:
    return None
  return f if math.isfinite(f) else None


def _load_json(text: str, where: str):
  """json.loads with every parse failure as a ValueError naming `where`: malformed text, ints past Python's
  digit limit (a plain ValueError) and nesting deep enough to exhaust the recursion limit."""
  try:
    return json.loads(text)
  except (ValueError, RecursionError) as e:
    raise ValueError(f"{where}: not valid JSON ({type(e).__name__}: {str(e)[:200]})") from None


def _episode_file(path: str, rel, where: str, key: str) -> str:
  """The file a step's `image`/`goal` names, refused unless it lies inside the episode directory.

  The path is relative to the episode directory; an absolute path, `..` components or a symlink that
  resolve outside it are refused, so a crafted recording cannot make the reader open arbitrary files."""
  if not isinstance(rel, str) or not rel.strip():
    raise ValueError(f"{where}: {key!r} must be a non-empty string (a path relative to the episode directory), "
                     f"got {rel!r}")
  if "\0" in rel:
    raise ValueError(f"{where}: {key!r} contains a NUL character")
  if os.path.isabs(rel):
    raise ValueError(f"{where}: {key!r} is an absolute path {rel!r}; paths must be relative to the episode "
                     f"directory")
  root = os.path.realpath(path)
  full = os.path.realpath(os.path.join(root, rel))
  if full == root or os.path.commonpath([root, full]) != root:
    raise ValueError(f"{where}: {key!r} path {rel!r} resolves outside the episode directory {path} "
                     f"(to {full}); refused")
  return full


def read_metadata(path: str) -> dict[str, Any]:
  meta_file = os.path.join(path, EPISODE_FILE)
  if not os.path.exists(meta_file):
    raise ValueError(f"{meta_file}: missing: the episode was never closed (incomplete recording); close it or "
                     f"remove the directory")
  try:
    with open(meta_file, encoding="utf-8") as f:
      text = f.read()
  except (OSError, UnicodeDecodeError) as e:
    raise ValueError(f"{meta_file}: unreadable ({type(e).__name__}: {e})") from None
  meta = _load_json(text, meta_file)
  if not isinstance(meta, dict) or meta.get("format") != FORMAT:
    raise ValueError(f"{meta_file}: not a recorded episode (format must be {FORMAT!r})")
  version = meta.get("version")
  if not _is_int(version) or version != VERSION:
    raise ValueError(f"{meta_file}: 'version': format version {version!r}, this reader knows {VERSION}")
  n = meta.get("num_steps")
  if not _is_int(n) or n < 1:
    raise ValueError(f"{meta_file}: 'num_steps' must be a positive integer, got {n!r}")
  if not isinstance(meta.get("domain"), str) or not meta["domain"]:
    raise ValueError(f"{meta_file}: 'domain' must be a non-empty string, got {meta.get('domain')!r}")
  meta.setdefault("trajectory_id", os.path.basename(os.path.normpath(path)))
  for key, default in _META_DEFAULTS.items():
    meta.setdefault(key, default)
  for key in schema.EPISODE_META_FIELDS:
    if not isinstance(meta[key], str):
      raise ValueError(f"{meta_file}: {key!r} must be a string, got {meta[key]!r}")
  if not meta["trajectory_id"]:  # the train/val split is drawn from it: an empty id would lump episodes together
    raise ValueError(f"{meta_file}: 'trajectory_id' must be a non-empty string (or absent: the directory name)")
  if not isinstance(meta.get("extra", {}), dict):
    raise ValueError(f"{meta_file}: 'extra' must be a JSON object, got {meta['extra']!r}")
  return meta


# Integer step fields: (default, smallest allowed). The upper bound keeps them inside int64 storage.
_STEP_INTS = {"subgoal_index": (0, 0), "generation": (-1, -1)}
_MAX_INT = 2**31 - 1
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _parse_step(raw: str, t: int, where: str) -> dict[str, Any]:
  line = _load_json(raw, where)
  if not isinstance(line, dict):
    raise ValueError(f"{where}: a step must be a JSON object, got {type(line).__name__}")
  if "t" in line and (not _is_int(line["t"]) or line["t"] != t):
    raise ValueError(f"{where}: 't': step index {line['t']!r}, expected {t} (steps must be consecutive integers)")
  for key in ("image", "goal", "action"):
    if key not in line:
      raise ValueError(f"{where}: missing {key!r}")
  for key in ("image", "goal"):  # resolved against the episode directory (and refused outside it) when read
    if not isinstance(line[key], str) or not line[key].strip():
      raise ValueError(f"{where}: {key!r} must be a non-empty string (a path relative to the episode directory), "
                       f"got {line[key]!r}")
  try:
    act = int(A.parse_action(line["action"]))
  except ValueError as e:
    raise ValueError(f"{where}: 'action': {e}") from None
  try:
    executed = act if line.get("executed_action") is None else int(A.parse_action(line["executed_action"]))
  except ValueError as e:
    raise ValueError(f"{where}: 'executed_action': {e}") from None
  acceptable = line.get("acceptable")
  if acceptable is not None and not isinstance(acceptable, list):
    raise ValueError(f"{where}: 'acceptable' must be a list of actions or null, got {acceptable!r}")
  mask = _acceptable_mask(act, acceptable, where)
  pose = line.get("pose")
  if pose is None:
    pose = np.full(7, np.nan, np.float32)
  else:
    if not isinstance(pose, list) or len(pose) != 7 or not all(_is_number(v) for v in pose):
      raise ValueError(f"{where}: 'pose' must be 7 numbers (position mm, quaternion w x y z) or null, got {pose!r}")
    # Checked before the float32 cast, which would turn a number past its range into inf.
    values = [_finite_float(v) for v in pose]
    if any(v is None or abs(v) > _FLOAT32_MAX for v in values):
      raise ValueError(f"{where}: 'pose' must be finite numbers (null marks an unknown pose), got {pose!r}")
    pose = np.asarray(values, np.float32)
  ints = {}
  for key, (default, low) in _STEP_INTS.items():
    value = line.get(key, default)
    if not _is_int(value) or not low <= value <= _MAX_INT:
      raise ValueError(f"{where}: {key!r} must be an integer in [{low}, {_MAX_INT}], got {value!r}")
    ints[key] = value
  contact = line.get("contact", False)
  if not isinstance(contact, bool):  # "false" or 0 must not be read by truthiness
    raise ValueError(f"{where}: 'contact' must be true or false (a JSON bool), got {contact!r}")
  time_s = line.get("time_s")
  if time_s is not None and (not _is_number(time_s) or _finite_float(time_s) is None):
    raise ValueError(f"{where}: 'time_s' must be a finite number or null, got {time_s!r}")
  return {"image": line["image"], "goal": line["goal"], "action": act, "executed": executed, "acceptable": mask,
          "pose": pose, "contact": contact, **ints}


def read_episode(path: str) -> dict[str, Any]:
  """One recorded episode directory as a schema episode (frames resized to 64x85)."""
  meta = read_metadata(path)
  steps_file = os.path.join(path, STEPS_FILE)
  if not os.path.exists(steps_file):
    raise ValueError(f"{steps_file}: missing")
  try:
    with open(steps_file, encoding="utf-8") as f:
      lines = [ln for ln in f.read().splitlines() if ln.strip()]
  except (OSError, UnicodeDecodeError) as e:
    raise ValueError(f"{steps_file}: unreadable ({type(e).__name__}: {e})") from None
  if len(lines) != meta["num_steps"]:
    raise ValueError(f"{steps_file}: {len(lines)} steps, but {EPISODE_FILE} says {meta['num_steps']}")
  steps = [_parse_step(raw, t, f"{steps_file} line {t + 1} (step {t})") for t, raw in enumerate(lines)]
  goals: dict[str, np.ndarray] = {}
  images = []
  for t, s in enumerate(steps):
    where = f"{steps_file} line {t + 1} (step {t})"
    images.append(_read_image(_episode_file(path, s["image"], where, "image"), f"step {t}"))
    if s["goal"] not in goals:
      goals[s["goal"]] = _read_image(_episode_file(path, s["goal"], where, "goal"), f"goal of step {t}")
  n = len(steps)
  first, last = np.zeros(n, bool), np.zeros(n, bool)
  first[0], last[-1] = True, True
  ep = {"observation/image": np.stack(images), "observation/goal": np.stack([goals[s["goal"]] for s in steps]),
        "observation/pose": np.stack([s["pose"] for s in steps]),
        "action": np.asarray([s["action"] for s in steps], np.int64),
        "executed_action": np.asarray([s["executed"] for s in steps], np.int64),
        "acceptable": np.stack([s["acceptable"] for s in steps]), "is_first": first, "is_last": last,
        "generation": np.asarray([s["generation"] for s in steps], np.int64),
        "subgoal_index": np.asarray([s["subgoal_index"] for s in steps], np.int64),
        "contact": np.asarray([s["contact"] for s in steps], bool),
        **{k: meta[k] for k in schema.EPISODE_META_FIELDS}}
  schema.validate_episode(ep, where=path)
  return ep


def list_episodes(root: str) -> list[str]:
  """Episode directories under `root`, sorted by name (the dataset's episode order)."""
  if not os.path.isdir(root):
    raise ValueError(f"{root}: not a directory of recorded episodes")
  dirs = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)) and not d.startswith((".", "_")))
  if not dirs:
    raise ValueError(f"{root}: no episode directories (expected <root>/<episode>/{EPISODE_FILE})")
  return [os.path.join(root, d) for d in dirs]


def iter_recorded(root: str, skip_incomplete: bool = False) -> Iterator[dict[str, Any]]:
  """Schema episodes of every episode under `root`; incomplete ones raise unless `skip_incomplete`."""
  for path in list_episodes(root):
    if skip_incomplete and not os.path.exists(os.path.join(path, EPISODE_FILE)):
      continue
    yield read_episode(path)


def fingerprint(root: str, skip_incomplete: bool = False) -> str:
  """A short content hash of a recording (names, metadata and step lines): a changed directory builds anew."""
  h = hashlib.sha1()
  for path in list_episodes(root):
    if skip_incomplete and not os.path.exists(os.path.join(path, EPISODE_FILE)):
      continue
    h.update(os.path.basename(path).encode())
    for name in (EPISODE_FILE, STEPS_FILE):
      file = os.path.join(path, name)
      if os.path.exists(file):
        with open(file, "rb") as f:
          h.update(f.read())
  return h.hexdigest()[:10]
