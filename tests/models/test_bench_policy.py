"""`broncho bench policy`'s JSON: the issue's keys (kept stable) plus the bf16 and int8 steps, on the tiny variant."""
from broncho_jax.models import bench_policy

KEYS = {"step_ms_p50_late", "step_ms_p99_late", "step_ms_p50_early", "step_ms_p99_early", "train_samples_per_s",
        "batch", "params", "step_ms_p50_late_bf16", "step_ms_p50_early_bf16", "step_ms_p50_late_int8",
        "step_ms_p50_early_int8", "int8_top1_agreement", "int8_logit_max_rel_err", "allocator"}


def test_benchmark_policy_reports_every_key():
  out = bench_policy.benchmark_policy("tiny", stream_steps=3, train_steps=1, batch=2)
  assert set(out) == KEYS
  assert all(out[k] > 0 for k in KEYS - {"int8_logit_max_rel_err", "allocator"}) and out["batch"] == 2
  assert out["allocator"] in ("mimalloc", "glibc-hugetlb", "glibc")
  assert 0 <= out["int8_logit_max_rel_err"] < 0.05 and 0 <= out["int8_top1_agreement"] <= 1
  assert out["step_ms_p50_late"] <= out["step_ms_p99_late"]
