"""A small KL-regularised convolutional VAE for 64x85 endoscope frames; frozen once trained (the world model's
Enc/Dec).

No pretrained VAE can be downloaded here (IRASim uses SDXL's), so we train one with the shared core.

Shape choice: 85 columns do not halve even once, so frames are padded on the right, by edge replication, to
64x88 (88 = 8 x 11) and the decoder's output is cropped back to 85. Padding three columns loses nothing (a crop
to 84 would drop image content) and replication adds no artificial edge for the encoder to spend capacity
on. 64x88 allows both 4x (16x22 latent, `small`/`paper`) and 8x (8x11, SDXL's factor) downsampling.

Latent statistics: the encoder's posterior means have an arbitrary per-channel offset and scale (SD rescales
its latents by 0.18215 for the same reason); diffusion expects roughly unit variance. Like BatchNorm running
statistics, the model keeps running per-channel mean/std of the means (`nnx.BatchStat`, updated in training,
checkpointed with the weights), and `encode` returns standardised latents, `decode` undoes it. The frozen VAE
is self-contained: no separate statistics file to keep in sync.

Layers are initialised on the host with numpy (see `layers.py`: per-shape XLA init programs are slow here).
`dtype="bfloat16"` runs the convolutions in bfloat16 (float32 parameters, GroupNorm statistics in float32); the
posterior and the decoded frames come back float32, so losses and latent statistics are float32 as before.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from broncho_jax.models import layers
from broncho_jax.configs.model_configs import VAEConfig, vae_config  # noqa: F401  (re-exported: configs live apart from flax)


class Conv(nnx.Module):
  """3x3 (or kxk) SAME conv, NHWC, torch's default init (uniform +-1/sqrt(fan_in))."""

  def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, *, rngs: nnx.Rngs, zero: bool = False):
    self.stride = stride
    bound = 1.0 / math.sqrt(cin * kernel * kernel)
    shape = (kernel, kernel, cin, cout)
    self.kernel = nnx.Param(layers.constant(shape, 0.0) if zero else layers.init_uniform(rngs, shape, bound))
    self.bias = nnx.Param(layers.constant((cout,), 0.0) if zero else layers.init_uniform(rngs, (cout,), bound))

  def __call__(self, x: jax.Array) -> jax.Array:
    k = self.kernel.shape[0]
    pad = (k - 1) // 2
    y = jax.lax.conv_general_dilated(x, layers.like(self.kernel[...], x), (self.stride, self.stride),
                                     [(pad, pad), (pad, pad)], dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + layers.like(self.bias[...], y)


class GroupNorm(nnx.Module):

  def __init__(self, channels: int, groups: int, epsilon: float = 1e-6):
    self.groups, self.epsilon = groups, epsilon
    self.scale = nnx.Param(layers.constant((channels,), 1.0))
    self.bias = nnx.Param(layers.constant((channels,), 0.0))

  def __call__(self, x: jax.Array) -> jax.Array:
    b, h, w, c = x.shape
    g = x.reshape(b, h, w, self.groups, c // self.groups).astype(jnp.float32)   # statistics in float32
    mean = jnp.mean(g, axis=(1, 2, 4), keepdims=True)
    var = jnp.mean(jnp.square(g - mean), axis=(1, 2, 4), keepdims=True)
    g = (g - mean) * jax.lax.rsqrt(var + self.epsilon)
    return (g.reshape(b, h, w, c) * self.scale[...] + self.bias[...]).astype(x.dtype)


class ResBlock(nnx.Module):
  """GroupNorm -> SiLU -> conv, twice, plus the identity (or a 1x1 projection) skip."""

  def __init__(self, cin: int, cout: int, groups: int, *, rngs: nnx.Rngs):
    self.norm1, self.conv1 = GroupNorm(cin, groups), Conv(cin, cout, rngs=rngs)
    self.norm2, self.conv2 = GroupNorm(cout, groups), Conv(cout, cout, rngs=rngs)
    self.skip = Conv(cin, cout, kernel=1, rngs=rngs) if cin != cout else None

  def __call__(self, x: jax.Array) -> jax.Array:
    h = self.conv1(jax.nn.silu(self.norm1(x)))
    h = self.conv2(jax.nn.silu(self.norm2(h)))
    return h + (self.skip(x) if self.skip is not None else x)


def _upsample2(x: jax.Array) -> jax.Array:
  return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


class VAE(nnx.Module):
  """Frames (B, 64, 85, 3) in [0, 1] <-> standardised latents (B, h, w, latent_channels)."""

  def __init__(self, config: VAEConfig, *, rngs: nnx.Rngs):
    self.config = cfg = config.validate()
    ch, g = cfg.channels, cfg.groups
    self.conv_in = Conv(3, ch[0], rngs=rngs)
    enc = []
    for i, c in enumerate(ch):
      level = [ResBlock(c, c, g, rngs=rngs) for _ in range(cfg.blocks_per_level)]
      if i < len(ch) - 1:
        level.append(Conv(c, ch[i + 1], stride=2, rngs=rngs))   # the channel change rides on the resampling
      enc.append(nnx.List(level))
    self.enc = nnx.List(enc)
    self.enc_mid = ResBlock(ch[-1], ch[-1], g, rngs=rngs)
    self.enc_norm = GroupNorm(ch[-1], g)
    self.enc_out = Conv(ch[-1], 2 * cfg.latent_channels, rngs=rngs)   # posterior mean and log-variance

    self.dec_in = Conv(cfg.latent_channels, ch[-1], rngs=rngs)
    self.dec_mid = ResBlock(ch[-1], ch[-1], g, rngs=rngs)
    dec = []
    for i in range(len(ch) - 1, -1, -1):
      c = ch[i]
      level = [ResBlock(c, c, g, rngs=rngs) for _ in range(cfg.blocks_per_level)]
      if i > 0:
        level.append(Conv(c, ch[i - 1], rngs=rngs))   # applied after a nearest-neighbour 2x upsample
      dec.append(nnx.List(level))
    self.dec = nnx.List(dec)
    self.dec_norm = GroupNorm(ch[0], g)
    self.dec_out = Conv(ch[0], 3, rngs=rngs)
    zc = cfg.latent_channels
    self.latent_mean = nnx.BatchStat(layers.constant((zc,), 0.0))
    self.latent_std = nnx.BatchStat(layers.constant((zc,), 1.0))

  # ------------------------------------------------------------------ raw posterior (unstandardised)
  def posterior(self, images: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(mean, log-variance) of q(z | x), each (B, h, w, c), before standardisation."""
    cfg = self.config
    if images.shape[-3:] != (cfg.image_height, cfg.image_width, 3):
      raise ValueError(f"VAE expects (..., {cfg.image_height}, {cfg.image_width}, 3) frames, got {images.shape}")
    x = (jnp.asarray(images, jnp.float32) * 2.0 - 1.0).astype(layers.compute_dtype(cfg.dtype))
    x = jnp.pad(x, ((0, 0), (0, 0), (0, cfg.padded_width - cfg.image_width), (0, 0)), mode="edge")
    h = self.conv_in(x)
    for level in self.enc:
      for layer in level:
        h = layer(h)
    h = self.enc_out(jax.nn.silu(self.enc_norm(self.enc_mid(h))))
    mean, logvar = jnp.split(h.astype(jnp.float32), 2, axis=-1)
    return mean, jnp.clip(logvar, -30.0, 20.0)

  def decode_raw(self, z: jax.Array) -> jax.Array:
    """Unstandardised latents -> frames in roughly [0, 1] (unclipped, for the loss), cropped to 85 columns."""
    h = self.dec_mid(self.dec_in(z.astype(layers.compute_dtype(self.config.dtype))))
    for i, level in enumerate(self.dec):
      for layer in level:
        if isinstance(layer, Conv):
          h = _upsample2(h)
        h = layer(h)
    x = self.dec_out(jax.nn.silu(self.dec_norm(h))).astype(jnp.float32)
    return x[:, :, :self.config.image_width] * 0.5 + 0.5

  def update_latent_stats(self, mean: jax.Array) -> None:
    """Running per-channel mean/std of posterior means (call in training only)."""
    m = self.config.stats_momentum
    mu = jax.lax.stop_gradient(jnp.mean(mean, axis=(0, 1, 2)))
    sd = jax.lax.stop_gradient(jnp.std(mean, axis=(0, 1, 2)))
    self.latent_mean[...] = m * self.latent_mean[...] + (1 - m) * mu
    self.latent_std[...] = m * self.latent_std[...] + (1 - m) * sd

  # ------------------------------------------------------------------ frozen use: standardised latents
  def encode(self, images: jax.Array) -> jax.Array:
    """Posterior means, standardised per channel: the world model's z = Enc(o)."""
    mean, _ = self.posterior(images)
    return (mean - self.latent_mean[...]) / self.latent_std[...]

  def decode(self, z: jax.Array) -> jax.Array:
    """Standardised latents -> frames in [0, 1]: o = Dec(z)."""
    raw = z * self.latent_std[...] + self.latent_mean[...]
    return jnp.clip(self.decode_raw(raw), 0.0, 1.0)


def vae_loss(model: VAE, images_u8: jax.Array, key: jax.Array, kl_weight: float, recon: str = "l1",
             update_stats: bool = True) -> tuple[jax.Array, dict]:
  """recon + kl_weight * KL, both means per element (pixels / latent entries), on frames in [0, 1]."""
  x = jnp.asarray(images_u8, jnp.float32) / 255.0
  mean, logvar = model.posterior(x)
  if update_stats:
    model.update_latent_stats(mean)
  z = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
  x_hat = model.decode_raw(z)
  if recon == "l1":
    rec = jnp.mean(jnp.abs(x_hat - x))
  elif recon == "l2":
    rec = jnp.mean(jnp.square(x_hat - x))
  else:
    raise ValueError(f"unknown reconstruction loss {recon!r}; use 'l1' or 'l2'")
  kl = 0.5 * jnp.mean(jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar)
  mse = jnp.mean(jnp.square(jnp.clip(x_hat, 0, 1) - x))
  return rec + kl_weight * kl, {"recon": rec, "kl": kl, "psnr": -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))}


def psnr(a: jax.Array, b: jax.Array, data_range: float = 1.0) -> jax.Array:
  """Per-image PSNR (dB) over the last three axes (skimage.metrics.peak_signal_noise_ratio's formula)."""
  mse = jnp.mean(jnp.square(jnp.asarray(a, jnp.float32) - jnp.asarray(b, jnp.float32)), axis=(-3, -2, -1))
  return 10.0 * jnp.log10(data_range**2 / jnp.maximum(mse, 1e-12))

