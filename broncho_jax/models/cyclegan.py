"""CycleGAN (Zhu et al. 2017) in Flax NNX: real-style <-> virtual-style bronchoscopy frames.

The paper's style-transfer-augmented generation maps the real post-action frame of an exploration triplet
into the virtual domain so it can serve as a virtual goal. Architecture and losses follow the reference
implementation (junyanz/pytorch-CycleGAN-and-pix2pix): a ResNet generator (reflection padding, instance
norm without affine parameters, two stride-2 downsamplings, 6 or 9 residual blocks, transposed-conv
upsampling, tanh), a 70x70 PatchGAN discriminator (4x4 convs, LeakyReLU 0.2, no norm on the first layer),
weights drawn from N(0, 0.02), least-squares GAN loss, cycle loss x lambda (10), identity loss x 0.5 lambda,
and a 50-image history of generated frames per discriminator.

Images enter as uint8 (B, H, W, 3) and live in [-1, 1] inside. The generator pads H and W by reflection up
to a multiple of 2**n_down and crops back, so the 64x85 model frames (85 is odd) come out at 64x85.

Convolutions are our own small modules rather than nnx.Conv: their weights are drawn on the host
(`layers.init_normal`) so building the model compiles no per-shape XLA initialiser programs, which on this
2-core machine is most of the construction time (see `layers.py`).

`dtype="bfloat16"`: the four networks compute in bfloat16 (float32 parameters, instance-norm statistics in
float32); each returns float32, so the losses, the image histories and the translated frames are float32.
"""
from __future__ import annotations


import jax
import jax.numpy as jnp
from flax import nnx

from broncho_jax.models import layers
from broncho_jax.configs.model_configs import CycleGANConfig, cyclegan_config  # noqa: F401  (re-exported: configs live apart from flax)

_INIT_STD = 0.02  # Zhu et al.'s init_type="normal", init_gain=0.02 for every conv weight
_DN = ("NHWC", "HWIO", "NHWC")


# ------------------------------------------------------------------------------------------ layers
class Conv(nnx.Module):
  """A 2-D convolution with N(0, 0.02) weights and zero bias; `padding` is symmetric zero padding."""

  def __init__(self, din: int, dout: int, kernel: int, *, stride: int = 1, padding: int = 0, rngs: nnx.Rngs):
    self.stride, self.padding = stride, padding
    self.kernel = nnx.Param(layers.init_normal(rngs, (kernel, kernel, din, dout), _INIT_STD))
    self.bias = nnx.Param(layers.constant((dout,), 0.0))

  def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
    p = self.padding
    y = jax.lax.conv_general_dilated(x_BxHxWxC, layers.like(self.kernel.value, x_BxHxWxC),
                                     (self.stride, self.stride), [(p, p), (p, p)], dimension_numbers=_DN)
    return y + layers.like(self.bias.value, y)


class UpConv(nnx.Module):
  """Transposed 3x3 convolution doubling H and W (torch's ConvTranspose2d(k=3, s=2, p=1, output_padding=1))."""

  def __init__(self, din: int, dout: int, *, rngs: nnx.Rngs):
    self.kernel = nnx.Param(layers.init_normal(rngs, (3, 3, din, dout), _INIT_STD))
    self.bias = nnx.Param(layers.constant((dout,), 0.0))

  def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
    y = jax.lax.conv_transpose(x_BxHxWxC, layers.like(self.kernel.value, x_BxHxWxC), (2, 2), "SAME",
                               dimension_numbers=_DN)
    return y + layers.like(self.bias.value, y)


class ResizeConv(nnx.Module):
  """Nearest-neighbour x2 upsampling, then a reflection-padded 3x3 convolution (same output shape as UpConv)."""

  def __init__(self, din: int, dout: int, *, rngs: nnx.Rngs):
    self.conv = Conv(din, dout, 3, rngs=rngs)

  def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
    x = jnp.repeat(jnp.repeat(x_BxHxWxC, 2, axis=1), 2, axis=2)
    return self.conv(reflect_pad(x, 1))


def instance_norm(x_BxHxWxC: jax.Array, eps: float = 1e-5) -> jax.Array:
  """Per-image, per-channel normalisation over H and W, no affine parameters (torch's InstanceNorm2d default)."""
  x = x_BxHxWxC.astype(jnp.float32)   # statistics in float32 (a no-op for float32 activations)
  mean = jnp.mean(x, axis=(1, 2), keepdims=True)
  var = jnp.var(x, axis=(1, 2), keepdims=True)
  return ((x - mean) * jax.lax.rsqrt(var + eps)).astype(x_BxHxWxC.dtype)


def reflect_pad(x_BxHxWxC: jax.Array, p: int) -> jax.Array:
  return jnp.pad(x_BxHxWxC, ((0, 0), (p, p), (p, p), (0, 0)), mode="reflect")


# ------------------------------------------------------------------------------------------ networks
class ResnetBlock(nnx.Module):
  def __init__(self, dim: int, *, rngs: nnx.Rngs):
    self.conv1 = Conv(dim, dim, 3, rngs=rngs)
    self.conv2 = Conv(dim, dim, 3, rngs=rngs)

  def __call__(self, x):
    h = jax.nn.relu(instance_norm(self.conv1(reflect_pad(x, 1))))
    return x + instance_norm(self.conv2(reflect_pad(h, 1)))


class ResnetGenerator(nnx.Module):
  """c7s1-ngf, d(2ngf), d(4ngf), R(4ngf) x n_blocks, u(2ngf), u(ngf), c7s1-3, tanh (Johnson et al. / Zhu et al.)."""

  def __init__(self, cfg: CycleGANConfig, *, rngs: nnx.Rngs):
    self.n_down, self.dtype = cfg.n_down, cfg.dtype
    self.stem = Conv(3, cfg.ngf, 7, rngs=rngs)
    self.down = nnx.List([Conv(cfg.ngf * 2**i, cfg.ngf * 2**(i + 1), 3, stride=2, padding=1, rngs=rngs)
                          for i in range(cfg.n_down)])
    width = cfg.ngf * 2**cfg.n_down
    self.blocks = nnx.List([ResnetBlock(width, rngs=rngs) for _ in range(cfg.n_blocks)])
    up = UpConv if cfg.upsample == "transpose" else ResizeConv
    self.up = nnx.List([up(cfg.ngf * 2**(i + 1), cfg.ngf * 2**i, rngs=rngs)
                        for i in reversed(range(cfg.n_down))])
    self.head = Conv(cfg.ngf, 3, 7, rngs=rngs)

  def __call__(self, x_BxHxWx3: jax.Array) -> jax.Array:
    """Translated images in [-1, 1] from images in [-1, 1], same shape."""
    _, h, w, _ = x_BxHxWx3.shape
    m = 2**self.n_down
    ph, pw = -h % m, -w % m
    x = x_BxHxWx3.astype(layers.compute_dtype(self.dtype))
    x = jnp.pad(x, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="reflect") if ph or pw else x
    x = jax.nn.relu(instance_norm(self.stem(reflect_pad(x, 3))))
    for conv in self.down:
      x = jax.nn.relu(instance_norm(conv(x)))
    for block in self.blocks:
      x = block(x)
    for conv in self.up:
      x = jax.nn.relu(instance_norm(conv(x)))
    x = jnp.tanh(self.head(reflect_pad(x, 3)))
    return x[:, :h, :w].astype(jnp.float32)


class PatchDiscriminator(nnx.Module):
  """PatchGAN: C(ndf) [no norm], C(2ndf), C(4ndf) (stride 2), C(8ndf) (stride 1), 1-channel conv; 4x4, pad 1."""

  def __init__(self, cfg: CycleGANConfig, *, rngs: nnx.Rngs):
    chans = [cfg.ndf * min(2**i, 8) for i in range(cfg.d_layers + 1)]
    convs = [Conv(3, chans[0], 4, stride=2, padding=1, rngs=rngs)]
    convs += [Conv(chans[i - 1], chans[i], 4, stride=2, padding=1, rngs=rngs) for i in range(1, cfg.d_layers)]
    convs += [Conv(chans[-2], chans[-1], 4, stride=1, padding=1, rngs=rngs)]
    self.convs = nnx.List(convs)
    self.head = Conv(chans[-1], 1, 4, stride=1, padding=1, rngs=rngs)
    self.dtype = cfg.dtype

  def __call__(self, x_BxHxWx3: jax.Array) -> jax.Array:
    """Per-patch realness scores (B, H', W', 1) (LSGAN targets: 1 real, 0 fake)."""
    x = self.convs[0](x_BxHxWx3.astype(layers.compute_dtype(self.dtype)))
    x = jax.nn.leaky_relu(x, 0.2)
    for conv in self.convs[1:]:
      x = jax.nn.leaky_relu(instance_norm(conv(x)), 0.2)
    return self.head(x).astype(jnp.float32)


# ------------------------------------------------------------------------------------------ history pool
class HistoryPool(nnx.Variable):
  """Non-trainable state of an image history: carried by the trainer beside the params, never differentiated."""


class ImageHistory(nnx.Module):
  """Zhu et al.'s ImagePool: up to `size` generated images the discriminator is also shown (Shrivastava et al.)."""

  def __init__(self, size: int, height: int, width: int):
    self.size = size
    self.images = HistoryPool(jnp.zeros((max(size, 1), height, width, 3), jnp.float32))
    self.count = HistoryPool(jnp.zeros((), jnp.int32))

  def __call__(self, new_BxHxWx3: jax.Array, key: jax.Array) -> jax.Array:
    """The images to show the discriminator for this batch; updates the stored history in place."""
    out, images, count = pool_query(self.images.value, self.count.value, new_BxHxWx3, key, self.size)
    self.images.value, self.count.value = images, count
    return out


def pool_query(images_NxHxWx3: jax.Array, count: jax.Array, new_BxHxWx3: jax.Array, key: jax.Array,
               size: int) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(returned images, new pool, new count), image by image in batch order, as ImagePool.query:

  while the pool holds fewer than `size` images, a new image is stored and returned; once full, with
  probability 0.5 a uniformly chosen stored image is returned and replaced by the new one, otherwise the
  new image is returned and the pool is unchanged. `size` 0 returns the new images (no pool).
  """
  new = jax.lax.stop_gradient(new_BxHxWx3)
  if size == 0:
    return new, images_NxHxWx3, count

  def one(carry, xs):
    pool, n = carry
    img, k = xs
    k_swap, k_idx = jax.random.split(k)
    filling = n < size
    swap = (~filling) & (jax.random.uniform(k_swap) > 0.5)
    slot = jnp.where(filling, n, jax.random.randint(k_idx, (), 0, size))
    out = jnp.where(swap, pool[slot], img)
    pool = jnp.where(filling | swap, pool.at[slot].set(img), pool)
    return (pool, jnp.minimum(n + 1, size)), out

  keys = jax.random.split(key, new.shape[0])
  (images, count), out = jax.lax.scan(one, (images_NxHxWx3, count), (new, keys))
  return out, images, count


# ------------------------------------------------------------------------------------------ the pair of GANs
class CycleGAN(nnx.Module):
  """G_rv: real -> virtual, G_vr: virtual -> real, D_r / D_v judge each domain, one history per discriminator."""

  def __init__(self, cfg: CycleGANConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    self.g_rv = ResnetGenerator(cfg, rngs=rngs)
    self.g_vr = ResnetGenerator(cfg, rngs=rngs)
    self.d_r = PatchDiscriminator(cfg, rngs=rngs)
    self.d_v = PatchDiscriminator(cfg, rngs=rngs)
    self.pool_r = ImageHistory(cfg.pool_size, cfg.height, cfg.width)   # generated real-style frames, for D_r
    self.pool_v = ImageHistory(cfg.pool_size, cfg.height, cfg.width)   # generated virtual frames, for D_v

  def translate(self, real_uint8: jax.Array) -> jax.Array:
    """real uint8 (B, H, W, 3) -> virtual-style uint8 frames (the synthesis direction)."""
    return to_uint8(self.g_rv(to_signed(real_uint8)))


def to_signed(images_uint8: jax.Array) -> jax.Array:
  return images_uint8.astype(jnp.float32) / 127.5 - 1.0


def to_uint8(images_signed: jax.Array) -> jax.Array:
  return jnp.round((jnp.clip(images_signed, -1.0, 1.0) + 1.0) * 127.5).astype(jnp.uint8)


# ------------------------------------------------------------------------------------------ losses
def lsgan(pred: jax.Array, target: float) -> jax.Array:
  """Least-squares GAN loss (Mao et al.): mean squared distance of the patch scores to the target label."""
  return jnp.mean(jnp.square(pred - target))


def frozen(module: nnx.Module) -> nnx.Module:
  """A copy of `module` whose parameters are behind stop_gradient (a network another loss must not train)."""
  graphdef, state = nnx.split(module)
  return nnx.merge(graphdef, jax.lax.stop_gradient(state))


def generator_loss(model: CycleGAN, real: jax.Array, virtual: jax.Array):
  """(loss_G, fake virtual, fake real, metrics) for images in [-1, 1]; the discriminators are frozen here."""
  cfg = model.cfg
  d_r, d_v = frozen(model.d_r), frozen(model.d_v)
  fake_v = model.g_rv(real)
  fake_r = model.g_vr(virtual)
  cycle_r = jnp.mean(jnp.abs(model.g_vr(fake_v) - real))
  cycle_v = jnp.mean(jnp.abs(model.g_rv(fake_r) - virtual))
  adv_v, adv_r = lsgan(d_v(fake_v), 1.0), lsgan(d_r(fake_r), 1.0)
  lam = cfg.lambda_cycle
  loss = adv_v + adv_r + lam * (cycle_r + cycle_v)
  metrics = {"g_adv_v": adv_v, "g_adv_r": adv_r, "cycle_r": cycle_r, "cycle_v": cycle_v}
  if cfg.lambda_identity > 0:  # G_rv should leave a frame that already looks virtual alone, and G_vr a real one
    idt_v = jnp.mean(jnp.abs(model.g_rv(virtual) - virtual))
    idt_r = jnp.mean(jnp.abs(model.g_vr(real) - real))
    loss = loss + lam * cfg.lambda_identity * (idt_v + idt_r)
    metrics.update(idt_v=idt_v, idt_r=idt_r)
  metrics["loss_g"] = loss
  return loss, fake_v, fake_r, metrics


def discriminator_loss(model: CycleGAN, real: jax.Array, virtual: jax.Array, shown_fake_r: jax.Array,
                       shown_fake_v: jax.Array):
  """(loss_D_r + loss_D_v, metrics); each is 0.5 (MSE to 1 on real + MSE to 0 on fakes), the fakes detached."""
  fake_r, fake_v = jax.lax.stop_gradient(shown_fake_r), jax.lax.stop_gradient(shown_fake_v)
  d_r = 0.5 * (lsgan(model.d_r(real), 1.0) + lsgan(model.d_r(fake_r), 0.0))
  d_v = 0.5 * (lsgan(model.d_v(virtual), 1.0) + lsgan(model.d_v(fake_v), 0.0))
  return d_r + d_v, {"d_r": d_r, "d_v": d_v}


def cyclegan_loss(model: CycleGAN, real_uint8: jax.Array, virtual_uint8: jax.Array, key: jax.Array):
  """One scalar whose gradient is loss_G's for the generators and loss_D's for the discriminators.

  The generator loss sees the discriminators through stop_gradient and the discriminator loss sees the
  generated frames through stop_gradient, so d(total)/dG = d(loss_G)/dG and d(total)/dD = d(loss_D)/dD
  (tests/models/test_cyclegan.py checks both). The updates are simultaneous where the reference alternates
  (G step, then D step), but the reference's D step also uses the fakes made before its G step and its G
  step the D before the D step, and Adam is per-parameter, so one Adam over both trees takes the same steps
  as its two optimisers. Global-norm clipping would couple the two and is left off. Updates the pools.
  """
  real, virtual = to_signed(real_uint8), to_signed(virtual_uint8)
  loss_g, fake_v, fake_r, metrics = generator_loss(model, real, virtual)
  k_r, k_v = jax.random.split(key)
  shown_r = model.pool_r(fake_r, k_r)
  shown_v = model.pool_v(fake_v, k_v)
  loss_d, d_metrics = discriminator_loss(model, real, virtual, shown_r, shown_v)
  return loss_g + loss_d, {**metrics, **d_metrics, "loss_d": loss_d}
