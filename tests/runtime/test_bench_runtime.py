"""`broncho bench runtime`: exported bundles timed through the runtime's Policy.step, on the tiny variant."""
import json

from broncho_jax import cli
from broncho_jax.bench import runtime as bench_runtime


def test_bench_runtime_times_each_exported_format(tmp_path):
  paths = bench_runtime.export_paper_bundles(str(tmp_path), ("float32", "int8"), variant="tiny")
  out = bench_runtime.bench_bundles(paths, steps=4, warmup=1, chunk=2)
  assert set(out) == {"float32", "int8"}
  for name, fig in out.items():
    assert fig["quantize"] == name and fig["fusion"] == "late"
    assert 0 < fig["step_ms_p50"] <= fig["step_ms_p99"] and fig["num_parameters"] > 0
  # int8 kernels: the weights file is smaller, the parameter count the same plus per-channel scales.
  assert out["int8"]["weights_mb"] < out["float32"]["weights_mb"]
  assert out["int8"]["num_parameters"] > out["float32"]["num_parameters"]


def test_bench_runtime_cli_on_given_bundles(tiny_bundle, capsys):
  assert cli.main(["bench", "runtime", "--bundle", tiny_bundle, "--steps", "3"]) == 0
  out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert out["steps"] == 3 and list(out["bundles"]) == ["tiny"]
  assert out["bundles"]["tiny"]["quantize"] == "float32" and out["allocator"]
