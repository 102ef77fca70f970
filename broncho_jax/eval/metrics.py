"""Closed-loop navigation metrics, as the paper's Methods define them, from per-trial records.

A `TrialRecord` is what one trajectory leaves behind: the action log, the final frames, the endpoint, the
timings. Nothing here knows how a record was produced (simulator, runtime session, a teleoperated expert run
read from a spreadsheet), so the same numbers come out for every method and every source.

Definitions (paper, "Evaluation Metrics" and "Statistical Analysis"; ambiguities resolved as noted):
- success: the trial followed the planned route and reached the target structure. A wrong-branch entry ends
  the trial and the previous segment is its endpoint; the producer records that (`closed_loop.run_trials`
  does), this module only reads `success` and `max_generation`.
- maximum generation reached along the route (trachea = 0).
- SSIM (visual alignment consistency): the best pair, one frame from each, within the final 30 frames of the
  run and of the expert's run. Frames are uint8 (scaled by 1/255) or floats in [0, 1].
- action count: every discrete command, the subgoal switch included.
- procedure time, first action to terminal state: a measured `procedure_time_s` when the record has one
  (human operators), otherwise motion actions x dwell + compute + LLM waits. The switch gets no dwell: the
  paper's timing table omits "decision actions without physical execution" from robot execution time.
- endpoint distance: Euclidean distance (mm) from the run's endpoint to the expert's endpoint.
- nodule distance: Euclidean distance (mm) from the endpoint to the nodule target, when the trial has one.
- lateral-adjustment rate ("steering frequency") and forward-progression rate ("longitudinal speed"): the
  paper gives no formula. Its argument (a uniform computational cadence caps the agent's longitudinal speed,
  a hesitating junior has a lower steering rate) only makes sense per unit time, so both are commands per
  minute of procedure time: bends (left/right/up/down) and forward commands. x 2 mm gives forward mm/min.
Aggregates are mean and sample SD (ddof=1), the paper's "mean +- SD".
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from broncho_jax.actions import BEND_ACTIONS, DEFAULT_DWELL_S, NUM_ACTIONS, Action

SSIM_WINDOW = 30  # frames at the end of each run searched for the best-matching pair (paper: 30)

# Metric names in report order; every per-trial dict carries these keys (None where undefined).
METRICS = ("success", "max_generation", "ssim", "action_count", "procedure_time_s", "endpoint_distance_mm",
           "nodule_distance_mm", "lateral_adjustment_per_min", "forward_progression_per_min")


@dataclasses.dataclass
class TrialRecord:
  """One trajectory of one method. Positions in mm; times in seconds; actions as `Action` ints."""
  target: str
  method: str
  success: bool
  max_generation: int
  actions: Sequence[int]
  seed: int = 0
  condition: str = ""                      # e.g. "clean" / "artifact": a second grouping axis
  target_generation: int | None = None     # generation of the planned target segment
  frames: np.ndarray | None = None         # (T, H, W, C) frames of this run (only the last 30 are used)
  expert_frames: np.ndarray | None = None  # (T', H, W, C) the expert's run on the same target
  endpoint_mm: np.ndarray | None = None
  expert_endpoint_mm: np.ndarray | None = None
  nodule_mm: np.ndarray | None = None
  compute_s: float = 0.0                   # capture + inference + planning over the whole trial
  llm_wait_s: float = 0.0                  # time waiting on strategic (LLM) guidance
  dwell_s: float = DEFAULT_DWELL_S         # fixed safety window after each motion command
  procedure_time_s: float | None = None    # measured wall time; replaces the model above when given

  def __post_init__(self):
    self.actions = np.asarray(self.actions, np.int64).reshape(-1)
    if self.actions.size and (self.actions.min() < 0 or self.actions.max() >= NUM_ACTIONS):
      raise ValueError(f"trial {self.method}/{self.target}: actions must be in 0..{NUM_ACTIONS - 1}, "
                       f"got {sorted(set(self.actions.tolist()))}")
    if self.max_generation < 0:
      raise ValueError(f"trial {self.method}/{self.target}: max_generation {self.max_generation} < 0")
    for name in ("compute_s", "llm_wait_s", "dwell_s"):
      if getattr(self, name) < 0:
        raise ValueError(f"trial {self.method}/{self.target}: {name} is negative ({getattr(self, name)})")
    for name in ("endpoint_mm", "expert_endpoint_mm", "nodule_mm"):
      value = getattr(self, name)
      if value is not None:
        value = np.asarray(value, np.float64).reshape(-1)
        if value.shape != (3,):
          raise ValueError(f"trial {self.method}/{self.target}: {name} must be 3 coordinates, got {value.shape}")
        setattr(self, name, value)


_ARRAY_FIELDS = {"frames", "expert_frames", "endpoint_mm", "expert_endpoint_mm", "nodule_mm"}


def record_from_dict(d: Mapping[str, Any]) -> TrialRecord:
  """A TrialRecord from a plain dict (e.g. a JSON row); unknown keys are an error, not silently dropped."""
  names = {f.name for f in dataclasses.fields(TrialRecord)}
  unknown = set(d) - names
  if unknown:
    raise ValueError(f"unknown trial record fields {sorted(unknown)}; known: {sorted(names)}")
  return TrialRecord(**{k: (np.asarray(v) if k in _ARRAY_FIELDS and v is not None else v) for k, v in d.items()})


def record_from_trial(result, method: str, **fields) -> TrialRecord:
  """Adapter for `closed_loop.TrialResult` (read by attribute, so this module does not import the simulator)."""
  log = result.action_log if result.action_log is not None else np.zeros(0, np.int64)
  base = dict(target=result.target, method=method, success=bool(result.success),
              max_generation=int(result.max_generation), actions=log,
              target_generation=int(result.terminal_generation), frames=result.frames,
              endpoint_mm=result.endpoint, expert_endpoint_mm=result.expert_endpoint)
  base.update(fields)
  return TrialRecord(**base)


def attach_expert(records: Iterable[TrialRecord], expert_method: str = "expert") -> list[TrialRecord]:
  """Copies of `records` whose missing expert frames / endpoint come from the expert's run on the same target
  (and condition). The expert's own records are returned unchanged."""
  records = list(records)
  experts: dict[tuple[str, str], TrialRecord] = {}
  for r in records:
    if r.method == expert_method:
      key = (r.target, r.condition)
      if key in experts:
        raise ValueError(f"two {expert_method!r} runs for target {r.target!r} condition {r.condition!r}; "
                         "attach the expert per trial instead")
      experts[key] = r
  out = []
  for r in records:
    e = experts.get((r.target, r.condition)) or experts.get((r.target, ""))
    if r.method == expert_method or e is None:
      out.append(r)
      continue
    out.append(dataclasses.replace(
        r, expert_frames=r.expert_frames if r.expert_frames is not None else e.frames,
        expert_endpoint_mm=r.expert_endpoint_mm if r.expert_endpoint_mm is not None else e.endpoint_mm))
  return out


# ----------------------------------------------------------------------------------------------------------
# Per-trial metrics


def action_count(actions: Sequence[int]) -> int:
  """Every discrete command, the subgoal switch included (paper: "including target switch actions")."""
  return int(np.asarray(actions).size)


def motion_count(actions: Sequence[int]) -> int:
  return int(np.sum(np.asarray(actions) != int(Action.SWITCH)))


def procedure_time_s(rec: TrialRecord) -> float:
  """Measured time if recorded, else motion actions x dwell + compute + LLM waits (the switch has no dwell)."""
  if rec.procedure_time_s is not None:
    if rec.procedure_time_s < 0:
      raise ValueError(f"trial {rec.method}/{rec.target}: procedure_time_s is negative")
    return float(rec.procedure_time_s)
  return motion_count(rec.actions) * float(rec.dwell_s) + float(rec.compute_s) + float(rec.llm_wait_s)


def action_rates_per_min(actions: Sequence[int], time_s: float) -> tuple[float | None, float | None]:
  """(lateral-adjustment, forward-progression) commands per minute; None when no time elapsed."""
  if not time_s > 0:
    return None, None
  a = np.asarray(actions)
  minutes = time_s / 60.0
  bends = int(np.isin(a, [int(b) for b in BEND_ACTIONS]).sum())
  forward = int((a == int(Action.FORWARD)).sum())
  return bends / minutes, forward / minutes


def _as_unit_float(frames: np.ndarray) -> np.ndarray:
  frames = np.asarray(frames)
  if frames.dtype == np.uint8:
    return frames.astype(np.float32) / 255.0
  if not np.issubdtype(frames.dtype, np.floating):
    raise ValueError(f"frames must be uint8 or float in [0, 1], got {frames.dtype}")
  return frames.astype(np.float32)


def ssim_best_pair(frames: np.ndarray, expert_frames: np.ndarray, window: int = SSIM_WINDOW
                   ) -> tuple[float, int, int]:
  """(SSIM, i, j) of the best pair within the last `window` frames of each run; i, j index the full runs."""
  from broncho_jax.metrics.ssim import best_pair  # jax only where SSIM is asked for
  a, b = np.asarray(frames), np.asarray(expert_frames)
  if a.ndim != 4 or b.ndim != 4 or a.shape[1:] != b.shape[1:] or not len(a) or not len(b):
    raise ValueError(f"frames must be two non-empty (T, H, W, C) stacks of one image size, got {a.shape} "
                     f"and {b.shape}")
  if window < 1:
    raise ValueError(f"window must be >= 1, got {window}")
  a_off, b_off = max(len(a) - window, 0), max(len(b) - window, 0)
  value, i, j = best_pair(_as_unit_float(a[a_off:]), _as_unit_float(b[b_off:]))
  return float(value), int(i) + a_off, int(j) + b_off


def _distance(p: np.ndarray | None, q: np.ndarray | None) -> float | None:
  if p is None or q is None:
    return None
  return float(np.linalg.norm(np.asarray(p, np.float64) - np.asarray(q, np.float64)))


def trial_metrics(rec: TrialRecord, window: int = SSIM_WINDOW) -> dict[str, float | None]:
  """Every metric of one trial, keys as METRICS; None where the record lacks what a metric needs."""
  t = procedure_time_s(rec)
  lateral, forward = action_rates_per_min(rec.actions, t)
  ssim_value = None
  if rec.frames is not None and rec.expert_frames is not None:
    ssim_value = ssim_best_pair(rec.frames, rec.expert_frames, window)[0]
  return {
      "success": float(bool(rec.success)), "max_generation": float(rec.max_generation), "ssim": ssim_value,
      "action_count": float(action_count(rec.actions)), "procedure_time_s": t,
      "endpoint_distance_mm": _distance(rec.endpoint_mm, rec.expert_endpoint_mm),
      "nodule_distance_mm": _distance(rec.endpoint_mm, rec.nodule_mm),
      "lateral_adjustment_per_min": lateral, "forward_progression_per_min": forward,
  }


def per_trial_rows(records: Iterable[TrialRecord], window: int = SSIM_WINDOW) -> list[dict[str, Any]]:
  """One flat row per trial: identity fields + trial_metrics (what tables, t-tests and plots read)."""
  rows = []
  for r in records:
    rows.append({"target": r.target, "method": r.method, "seed": int(r.seed), "condition": r.condition,
                 "target_generation": r.target_generation, **trial_metrics(r, window)})
  return rows


# ----------------------------------------------------------------------------------------------------------
# Aggregates


def group_key(row: Mapping[str, Any], by: str | Sequence[str]) -> str:
  fields = (by,) if isinstance(by, str) else tuple(by)
  return "/".join(str(row[f]) for f in fields)


def group_rows(rows: Iterable[Mapping[str, Any]], by: str | Sequence[str] = "method") -> dict[str, list]:
  groups: dict[str, list] = {}
  for row in rows:
    groups.setdefault(group_key(row, by), []).append(row)
  return groups


def mean_sd(values: Iterable[float | None]) -> dict[str, float | int | None]:
  """Mean, sample SD (ddof=1; None for a single value) and n over the values that are not None."""
  v = np.asarray([x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))],
                 np.float64)
  if v.size == 0:
    return {"mean": None, "sd": None, "n": 0}
  return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else None, "n": int(v.size)}


def aggregate(records: Iterable[TrialRecord] | Iterable[Mapping[str, Any]], by: str | Sequence[str] = "method",
              window: int = SSIM_WINDOW) -> dict[str, dict[str, dict]]:
  """{group: {metric: {mean, sd, n}}} over trials (records, or rows from per_trial_rows). `by` is a field
  name or a tuple of them (keys joined with '/'). success's mean is the success rate."""
  rows = as_rows(records, window)
  return {g: {m: mean_sd(r[m] for r in members) for m in METRICS} for g, members in group_rows(rows, by).items()}


def as_rows(records, window: int = SSIM_WINDOW) -> list[dict[str, Any]]:
  """Rows from records (metrics computed) or from rows already made (copied), so callers accept either."""
  return [per_trial_rows([r], window)[0] if isinstance(r, TrialRecord) else dict(r) for r in records]


def _generation_rows(records) -> list[dict[str, Any]]:
  """Identity and generation fields only: no SSIM is computed for the generation tables."""
  return [{"method": r.method, "condition": r.condition, "target": r.target, "seed": r.seed,
           "max_generation": r.max_generation, "target_generation": r.target_generation}
          if isinstance(r, TrialRecord) else dict(r) for r in records]


def generation_frequency(records, by: str | Sequence[str] = "method", max_generation: int | None = None
                         ) -> dict[str, dict[str, list]]:
  """Per group, how many trajectories reached at least generation g (g = 0..G) and that fraction
  (the paper's "frequency with which each method reached specific bronchial generations")."""
  rows = _generation_rows(records)
  top = max_generation if max_generation is not None else int(max((r["max_generation"] for r in rows), default=0))
  out = {}
  for g, members in group_rows(rows, by).items():
    reached = np.asarray([r["max_generation"] for r in members], np.float64)
    counts = [int((reached >= k).sum()) for k in range(top + 1)]
    out[g] = {"generation": list(range(top + 1)), "count": counts,
              "fraction": [c / len(members) for c in counts], "n": len(members)}
  return out


def success_by_generation(records, by: str | Sequence[str] = "method") -> dict[str, dict[str, list]]:
  """Per group and generation g: among trials whose target lies at generation >= g (all trials where the
  target generation is unknown), the fraction that reached g on the planned route ("80% success to the
  eighth generation"). Generations no trial plans to reach are left out."""
  rows = _generation_rows(records)
  out = {}
  for key, members in group_rows(rows, by).items():
    reached = np.asarray([r["max_generation"] for r in members], np.float64)
    planned = np.asarray([np.inf if r.get("target_generation") is None else r["target_generation"]
                          for r in members], np.float64)
    finite = planned[np.isfinite(planned)]
    top = int(max(finite.max() if finite.size else 0, reached.max() if reached.size else 0))
    gens, n, ok = [], [], []
    for g in range(top + 1):
      eligible = planned >= g
      if eligible.any():
        gens.append(g)
        n.append(int(eligible.sum()))
        ok.append(int((reached[eligible] >= g).sum()))
    out[key] = {"generation": gens, "n": n, "reached": ok, "rate": [k / m for k, m in zip(ok, n)]}
  return out
