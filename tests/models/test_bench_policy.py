"""`broncho bench policy`'s JSON: the issue's keys (kept stable) plus the bf16 and int8 steps, on the tiny variant;
with torch importable, the PyTorch eager baseline's keys and its network (the same sizes as ours)."""
import numpy as np
import pytest

from broncho_jax.bench import policy as bench_policy
from broncho_jax.bench import torch_policy as bench_torch
from broncho_jax.models.gnm import build_policy
from broncho_jax.models.reactive import count_params, reactive_config
from tests.model_helpers import assert_input_dependent

KEYS = {"step_ms_p50_late", "step_ms_p99_late", "step_ms_p50_early", "step_ms_p99_early", "train_samples_per_s",
        "batch", "params", "step_ms_p50_late_bf16", "step_ms_p50_early_bf16", "step_ms_p50_late_int8",
        "step_ms_p50_early_int8", "int8_top1_agreement", "int8_logit_max_rel_err", "allocator"}
TORCH_KEYS = {"torch_version", "torch_eager_train_samples_per_s_nchw", "torch_eager_train_samples_per_s_channels_last",
              "train_speedup_vs_torch_eager", "torch_eager_step_ms_p50_late", "torch_eager_step_ms_p50_early",
              "step_speedup_vs_torch_eager_late", "step_speedup_vs_torch_eager_early"}


def test_benchmark_policy_reports_every_key():
  out = bench_policy.benchmark_policy("tiny", stream_steps=3, train_steps=1, batch=2, torch_reference=False)
  assert set(out) == KEYS
  assert all(out[k] > 0 for k in KEYS - {"int8_logit_max_rel_err", "allocator"}) and out["batch"] == 2
  assert out["allocator"] in ("mimalloc", "glibc-hugetlb", "glibc")
  assert 0 <= out["int8_logit_max_rel_err"] < 0.05 and 0 <= out["int8_top1_agreement"] <= 1
  assert out["step_ms_p50_late"] <= out["step_ms_p99_late"]


def test_the_torch_baseline_is_required_only_when_asked_for(monkeypatch):
  monkeypatch.setattr(bench_torch, "available", lambda: False)
  with pytest.raises(RuntimeError, match="needs torch"):
    bench_policy.benchmark_policy("tiny", torch_reference=True)


@pytest.fixture
def torch():
  return pytest.importorskip("torch", exc_type=ImportError)


@pytest.mark.parametrize("variant", ["tiny", "small", "paper"])
def test_the_torch_baseline_is_our_network_in_torch(torch, variant):
  """Same trainable parameters as ours (torch's TransformerEncoder keeps an unused copy of its template layer,
  and ViNT's unused `_fc` and distance head are left out), and a streaming step that equals its full forward."""
  cfg = reactive_config(variant)
  net = bench_torch.build_torch_vint(cfg)
  unused = ("decoder.sa_layer.", "_fc.", "dist_predictor.")
  used = sum(p.numel() for n, p in net.named_parameters() if not any(u in n for u in unused))
  assert used == count_params(build_policy("reactive", variant, seed=0, fusion="early"))
  if variant != "tiny":
    return
  for fusion in ("early", "late"):
    step = bench_torch.TorchStreamStep(reactive_config("tiny", fusion=fusion), frames=3)
    f = step.frames
    with torch.inference_mode():
      for t in range(1, 4):
        got = step()
        obs = torch.cat([f[(t - 2) % 3] if t > 1 else f[0], f[(t - 1) % 3]], 1)
        np.testing.assert_allclose(got, step.net(obs, step.goal).numpy(), rtol=1e-4, atol=1e-5)


def test_the_torch_baseline_computes_what_ours_does(torch):
  """Its weights imported into ours (SAME padding, not ViNT's 224x224 pads): the same observation and goal
  embeddings and logits."""
  import dataclasses

  from flax import nnx

  from broncho_jax.models import policy_step, torch_import
  from broncho_jax.bench import torch_reference
  from broncho_jax.models.reactive import ReactiveAgent
  cfg = reactive_config("tiny", normalize=False)
  rng = np.random.default_rng(0)
  obs = rng.uniform(0, 1, (2, 2, 64, 85, 3)).astype(np.float32)
  goal = rng.uniform(0, 1, (2, 64, 85, 3)).astype(np.float32)
  nchw = lambda x: torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
  frames = torch.cat([nchw(obs[:, 0]), nchw(obs[:, 1])], 1)
  net = torch_reference.calibrate_batchnorm(bench_torch.build_torch_vint(cfg, (64, 85)), frames, nchw(goal))
  sd = net.state_dict()
  imported = torch_import.vint_config_from_state_dict(torch_import.to_numpy(sd), width=cfg.width, depth=cfg.depth,
                                                     num_heads=cfg.num_heads, normalize=False, padding_size=None)
  assert dataclasses.replace(imported, dropout=cfg.dropout) == cfg
  model = ReactiveAgent(imported, rngs=nnx.Rngs(0))
  rep = torch_import.import_vint(model, sd)
  assert not rep.unused and not rep.kept_init
  model.eval()
  with torch.inference_mode():
    t_obs = net.compress_obs_enc(net.obs_encoder.pooled(nchw(obs[:, 1]))).numpy()
    t_goal = net.compress_goal_enc(net.goal_encoder.pooled(torch.cat([nchw(obs[:, 1]), nchw(goal)], 1))).numpy()
    want = net(frames, nchw(goal)).numpy()
  assert_input_dependent(t_obs, atol=2e-4)
  assert_input_dependent(want, atol=2e-4)
  np.testing.assert_allclose(model.encode_obs(obs[:, 1]), t_obs, rtol=2e-3, atol=2e-4)
  np.testing.assert_allclose(model.encode_goal(goal, obs[:, 1]), t_goal, rtol=2e-3, atol=2e-4)
  got = policy_step.full_forward_logits(policy_step.stream_params(model), obs, goal)
  np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-4)


def test_the_torch_baselines_efficientnet_is_the_librarys(torch):
  """The baseline's B0 (bench/torch_reference.py) is efficientnet_pytorch's, ViNT's library: the library's
  random-init state_dict loads into it strictly (the same names and shapes) and gives the same features."""
  enet = pytest.importorskip("efficientnet_pytorch", exc_type=ImportError)
  from broncho_jax.bench import torch_reference
  x = torch.from_numpy(np.random.default_rng(5).uniform(-1, 1, (2, 3, 64, 85)).astype(np.float32))
  # Not width 0.25: there the library's first block (8 -> 8 channels, stride 1) has no identity skip, since it
  # compares its decoded stride [1] with 1; this module's (and ours) has one. Width 0.5 has no such block.
  for cin, width in ((3, 1.0), (6, 0.5)):
    lib = enet.EfficientNet.from_name("efficientnet-b0", in_channels=cin, width_coefficient=width)
    lib = torch_reference.calibrate_batchnorm(lib, x.repeat(1, cin // 3, 1, 1))
    ours = torch_reference.EfficientNet(cin, width)
    ours.load_state_dict(lib.state_dict(), strict=True)
    with torch.no_grad():
      want = lib.extract_features(x.repeat(1, cin // 3, 1, 1))
      got = ours.eval().extract_features(x.repeat(1, cin // 3, 1, 1))
    assert want.shape == (2, torch_reference.round_filters(1280, width), 2, 2)
    assert_input_dependent(want.mean((2, 3)).numpy(), atol=1e-5)
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-3, atol=1e-4)   # swish kernels differ in rounding


def test_benchmark_policy_times_the_torch_baseline_beside_ours(torch):
  out = bench_policy.benchmark_policy("tiny", stream_steps=3, train_steps=1, batch=2, torch_reference=True)
  assert set(out) == KEYS | TORCH_KEYS and out["torch_version"] == torch.__version__
  assert all(out[k] > 0 for k in TORCH_KEYS - {"torch_version"})
  best = max(out["torch_eager_train_samples_per_s_nchw"], out["torch_eager_train_samples_per_s_channels_last"])
  assert out["train_speedup_vs_torch_eager"] == pytest.approx(out["train_samples_per_s"] / best, rel=0.02)
