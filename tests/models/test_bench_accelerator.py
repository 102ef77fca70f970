"""`broncho bench accelerator`: its keys, the batch fallback, and (slow) the whole --quick run through the CLI."""
import json

import pytest

from broncho_jax.bench import accelerator as A

REQUIRED = {"backend", "device_kind", "depthwise", "train_samples_per_s_f32", "train_samples_per_s_bf16",
            "step_ms_p50", "critic_decision_s"}
NUMBERS = ("train_samples_per_s_f32", "train_samples_per_s_bf16", "step_ms_p50", "critic_decision_s",
           "dit_train_samples_per_s")


def _check(out: dict) -> None:
  assert REQUIRED <= set(out), REQUIRED - set(out)
  assert out["backend"] == "cpu" and out["depthwise"] == "shift" and out["device_count"] >= 1
  for key in NUMBERS:
    assert isinstance(out[key], float) and out[key] > 0, (key, out[key])
  assert out["reference"]["paper_reactive_inference_ms_rtx4090"] == 6.5


def test_key_set_with_the_measurements_stubbed(monkeypatch):
  """Fast: the assembly and the environment keys; the measurements are the slow test's (and bench policy's)."""
  seen = {}

  def stub(keys):
    def measure(*args):
      seen[keys[0]] = args
      return {k: 1.5 for k in keys}
    return measure

  monkeypatch.setattr(A, "reactive_train", stub(["train_samples_per_s_f32", "train_samples_per_s_bf16"]))
  monkeypatch.setattr(A, "control_step", stub(["step_ms_p50", "step_ms_p99"]))
  monkeypatch.setattr(A, "critic_decision", stub(["critic_decision_s"]))
  monkeypatch.setattr(A, "dit_train", stub(["dit_train_samples_per_s"]))
  out = A.benchmark_accelerator(quick=True)
  _check(out)
  assert out["quick"] and seen["train_samples_per_s_f32"] == ("tiny", 8, 2)
  assert seen["critic_decision_s"][0] == "small"      # the smallest critic that rolls out the 5 steps it ranks
  full = A.SIZES["full"]
  assert (full["reactive"], full["train_batch"], full["critic"], full["dit"]) == ("paper", 256, "paper", "paper")


def test_a_batch_that_does_not_fit_is_halved():
  tried = []

  def make(batch):
    tried.append(batch)

    def step():
      if batch > 64:
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1.2GiB")
    return {"f32": step}

  batch, cases = A.largest_fitting(make, 256)
  assert batch == 64 and tried == [256, 128, 64] and set(cases) == {"f32"}
  with pytest.raises(ValueError):   # any other failure is not a memory limit: it propagates
    A.largest_fitting(lambda b: {"x": lambda: (_ for _ in ()).throw(ValueError("bad shape"))}, 8)


@pytest.mark.slow
def test_quick_bench_runs_through_the_cli(capsys):
  """Minutes on this CPU: XLA:CPU compiles the bfloat16 train step slowly (tests/models/test_mixed_precision.py).
  `cli.main` points its output at sys.stdout when it starts, so the JSON is read from the captured stdout."""
  from broncho_jax import cli
  assert cli.main(["bench", "accelerator", "--quick", "--json"]) == 0
  out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  print(json.dumps(out))
  _check(out)
  assert out["quick"] and out["train_batch"] == 8
