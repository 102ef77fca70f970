"""The trainer's accelerator switches: `train.profile_steps` traces, and the depthwise formulation in config.json."""
import glob
import json
import os

import pytest

from broncho_jax.models import efficientnet
from broncho_jax.train import accelerator, loop
from tests.train.toy_task import ToyTask, toy_config


def test_profile_steps_write_a_trace_tensorboard_and_perfetto_open(tmp_path):
  cfg = toy_config(4)
  cfg.train.eval_every, cfg.train.tensorboard = 0, False
  cfg.train.profile_steps = [1, 3]
  loop.train(cfg, str(tmp_path), ToyTask(), progress=False)
  # TensorBoard's profile plugin reads <logdir>/plugins/profile/<run>/<host>.xplane.pb; Perfetto the .trace.json.gz.
  xplanes = glob.glob(str(tmp_path / "plugins" / "profile" / "*" / "*.xplane.pb"))
  assert len(xplanes) == 1 and os.path.getsize(xplanes[0]) > 0, os.listdir(tmp_path)
  assert glob.glob(os.path.join(os.path.dirname(xplanes[0]), "*.trace.json.gz"))


def test_profile_window_is_checked_and_off_by_default():
  cfg = toy_config(2)
  assert accelerator.profile_window(cfg) is None
  cfg.train.profile_steps = []
  assert accelerator.profile_window(cfg) is None
  cfg.train.profile_steps = [2, 5]
  assert accelerator.profile_window(cfg) == (2, 5)
  for bad in ([3, 3], [4, 1], [1], [-1, 2]):
    cfg.train.profile_steps = bad
    with pytest.raises(ValueError, match="profile_steps"):
      accelerator.profile_window(cfg)


@pytest.mark.parametrize("backend,expected", [("cpu", "shift"), ("gpu", "grouped")])
def test_config_json_records_the_resolved_depthwise(tmp_path, monkeypatch, backend, expected):
  monkeypatch.setattr(efficientnet, "_backend", lambda: backend)
  cfg = toy_config(1)
  cfg.model.depthwise = "auto"
  accelerator.resolve_model_config(cfg)
  assert cfg.model.depthwise == expected
  loop.write_config(cfg, str(tmp_path))
  assert json.load(open(tmp_path / "config.json"))["model"]["depthwise"] == expected
  cfg.model.depthwise = "grouped"   # an explicit choice is kept
  accelerator.resolve_model_config(cfg)
  assert cfg.model.depthwise == "grouped"
