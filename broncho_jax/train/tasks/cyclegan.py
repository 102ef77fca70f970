"""CycleGAN (real <-> virtual style) as a task of the shared trainer, and loading a trained one back.

The shared core optimises one loss over one parameter tree with one optax chain. `models.cyclegan.cyclegan_loss`
is built for that: the sum of the generator loss (discriminators behind stop_gradient) and the discriminator
loss (generated frames behind stop_gradient), so its one gradient is each network's own (see its docstring).
The two 50-image histories are `HistoryPool` variables: non-Param state that `make_train_step` carries beside
the params and that the loss updates in its trace, as it does BatchNorm statistics.

Evaluation (`config.evals.style`): on held-out exploration triplets, the translated post-action frame against
the simulator's true virtual view at the post-action pose (SSIM), with the untranslated frame as the baseline.
"""
from __future__ import annotations

import copy
import functools

import jax
from flax import nnx

from broncho_jax.models import cyclegan as cg


class CycleGANTask:
  name = "cyclegan"

  def build_model(self, config, rngs: nnx.Rngs) -> nnx.Module:
    return cg.CycleGAN(cg.CycleGANConfig.from_dict(config.model.to_dict()), rngs=rngs)

  def loss(self, model, batch, rng, train: bool):
    del train  # no dropout, no running statistics: train and eval compute the same thing
    return cg.cyclegan_loss(model, batch["real"], batch["virtual"], rng)

  def eval_outputs(self, model, batch) -> dict:
    return {"translated": model.translate(batch["real"])}

  def train_iterator(self, config, local_batch: int, process_index: int, process_count: int):
    from data_pipeline import unpaired_input
    cfg = copy.deepcopy(config.input)
    cfg.batch_size, cfg.seed = int(local_batch), int(config.seed)
    return iter(unpaired_input.make_pipeline(cfg, shard_index=process_index, shard_count=process_count))

  def evaluate(self, config, eval_fn) -> dict:
    """eval/style/{ssim_translated, ssim_raw, ssim_gain, n} on the configured held-out triplets."""
    ev = config.get("evals", {}).get("style")
    if ev is None or not ev.get("path"):
      return {}
    from broncho_jax.metrics import image as image_metrics
    from data_pipeline import synthesis
    pairs = _cached_pairs(ev.path, int(ev.n), ev.get("split", "val"), float(config.input.val_fraction),
                          config.input.split_salt)
    translate = lambda real: eval_fn({"real": real})["translated"]  # noqa: E731
    translated = synthesis.translate_all(translate, pairs["post"], int(ev.get("batch_size", 16)), progress=False)
    res = image_metrics.quality_metrics(pairs["post"], translated, pairs["true_virtual"])
    return {f"eval/style/{k}": v for k, v in res.items()}


@functools.lru_cache(maxsize=2)
def _cached_pairs(path: str, n: int, split: str, val_fraction: float, salt: str) -> dict:
  # Rendering the true virtual views once per process: every periodic eval then only runs the generator.
  from data_pipeline import unpaired_input
  return unpaired_input.paired_frames(path, n, split=split, val_fraction=val_fraction, split_salt=salt)


# ------------------------------------------------------------------------------------------ a trained model
def make_translate_fn(model: cg.CycleGAN):
  """A jitted uint8 (B, H, W, 3) real -> uint8 virtual-style function of the model's G_rv (params as arguments)."""
  graphdef, params = nnx.split(model.g_rv)

  @jax.jit
  def translate(params, real_uint8):
    return cg.to_uint8(nnx.merge(graphdef, params)(cg.to_signed(real_uint8)))

  return lambda real_uint8: translate(params, real_uint8)
