"""Interleaved latency measurement shared by the benchmarks (`bench policy`, `bench runtime`).

This VM's speed swings ~1.6x from minute to minute, so variants timed one after another are not comparable.
`interleaved_times` runs them round-robin in chunks, so a slow spell falls on all of them alike.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np


def interleaved_times(calls: dict[str, Callable[[], object]], steps: int = 100, warmup: int = 5,
                      chunk: int = 10) -> dict[str, list[float]]:
  """{name: `steps` wall times in seconds} of `calls[name]()` (each call must return once its work is done),
  after `warmup` untimed calls each, the names taking turns `chunk` calls at a time."""
  for call in calls.values():
    for _ in range(warmup):
      call()
  times: dict[str, list[float]] = {name: [] for name in calls}
  for _ in range(-(-steps // chunk)):
    for name, call in calls.items():
      for _ in range(chunk):
        t0 = time.perf_counter()
        call()
        times[name].append(time.perf_counter() - t0)
  return {name: t[:steps] for name, t in times.items()}


def percentiles_ms(times_s: list[float]) -> tuple[float, float]:
  """(p50, p99) in milliseconds."""
  ms = np.asarray(times_s) * 1e3
  return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
