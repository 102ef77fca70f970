"""A small PyTorch re-implementation of ViNT's and GNM's networks: the PyTorch eager baseline that `broncho bench
policy` times beside ours (`bench_torch`), and the frame of the import parity tests, which put efficientnet_pytorch's
own EfficientNet-B0 (ViNT's library, the `torch` extra) in place of this module's (tests/models/test_models.py); a
test holds this module's B0 to the library's (tests/models/test_bench_policy.py).

Written from the public layouts (efficientnet_pytorch, torchvision's MobileNetV2, visualnav-transformer), with
their state_dict names, so that a state_dict made here has the keys and shapes a released checkpoint has.
EfficientNet pads statically for a nominal 224x224 input, as efficientnet_pytorch does. Importing this module
needs torch, which is not a dependency: the tests skip and the bench leaves its torch keys out without it.
"""
import math

import torch
from torch import nn
import torch.nn.functional as F

B0 = ((1, 3, 1, 1, 32, 16), (2, 3, 2, 6, 16, 24), (2, 5, 2, 6, 24, 40), (3, 3, 2, 6, 40, 80),
      (3, 5, 1, 6, 80, 112), (4, 5, 2, 6, 112, 192), (1, 3, 1, 6, 192, 320))


def round_filters(c, width):
  if width == 1.0:
    return c
  v = c * width
  r = max(8, int(v + 4) // 8 * 8)
  return int(r + 8 if r < 0.9 * v else r)


class StaticSameConv(nn.Conv2d):
  """Conv2dStaticSamePadding: pads for `image_size` (square, or (h, w)), whatever the real input size.
  Given the real (h, w) it is SAME padding, as ours without `padding_size`."""

  def __init__(self, cin, cout, k, stride=1, groups=1, bias=False, image_size=224):
    super().__init__(cin, cout, k, stride, groups=groups, bias=bias)
    h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
    ph, pw = (max((math.ceil(n / stride) - 1) * stride + k - n, 0) for n in (h, w))
    self.pad = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)   # F.pad order: left, right, top, bottom

  def forward(self, x):
    return super().forward(F.pad(x, self.pad))


def bn(c, eps=1e-3, momentum=0.01):
  return nn.BatchNorm2d(c, eps=eps, momentum=momentum)


class MBConvBlock(nn.Module):

  def __init__(self, cin, cout, k, s, e, image_size):
    super().__init__()
    mid = cin * e
    self.e, self.skip = e, s == 1 and cin == cout
    if e != 1:
      self._expand_conv, self._bn0 = StaticSameConv(cin, mid, 1, image_size=image_size), bn(mid)
    self._depthwise_conv = StaticSameConv(mid, mid, k, s, groups=mid, image_size=image_size)
    self._bn1 = bn(mid)
    sq = max(1, int(cin * 0.25))
    self._se_reduce, self._se_expand = nn.Conv2d(mid, sq, 1), nn.Conv2d(sq, mid, 1)
    self._project_conv, self._bn2 = StaticSameConv(mid, cout, 1, image_size=image_size), bn(cout)

  def forward(self, x):
    h = F.silu(self._bn0(self._expand_conv(x))) if self.e != 1 else x
    h = F.silu(self._bn1(self._depthwise_conv(h)))
    h = torch.sigmoid(self._se_expand(F.silu(self._se_reduce(F.adaptive_avg_pool2d(h, 1))))) * h
    h = self._bn2(self._project_conv(h))
    return h + x if self.skip else h


class EfficientNet(nn.Module):

  def __init__(self, in_channels=3, width=1.0, depth=1.0, image_size=224):
    super().__init__()
    size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    stem = round_filters(32, width)
    self._conv_stem, self._bn0 = StaticSameConv(in_channels, stem, 3, 2, image_size=size), bn(stem)
    size = tuple(math.ceil(n / 2) for n in size)
    blocks, cin = [], stem
    for r, k, s, e, _, o in B0:
      o, r = round_filters(o, width), int(math.ceil(depth * r))
      for i in range(r):
        blocks.append(MBConvBlock(cin if i == 0 else o, o, k, s if i == 0 else 1, e, size))
        if i == 0:
          size = tuple(math.ceil(n / s) for n in size)
      cin = o
    self._blocks = nn.ModuleList(blocks)
    head = round_filters(1280, width)
    self._conv_head, self._bn1 = StaticSameConv(cin, head, 1, image_size=size), bn(head)
    self._fc = nn.Linear(head, 1000)   # registered and unused, as in ViNT

  def extract_features(self, x):
    x = F.silu(self._bn0(self._conv_stem(x)))
    for block in self._blocks:
      x = block(x)
    return F.silu(self._bn1(self._conv_head(x)))

  def pooled(self, x):
    return pooled(self, x)


def pooled(encoder, x):
  """ViNT's encoding of a frame: the encoder's feature map, average-pooled (`_dropout` is the identity in eval).
  Any encoder with `extract_features`: this module's EfficientNet or efficientnet_pytorch's, which the parity
  tests swap in."""
  return F.adaptive_avg_pool2d(encoder.extract_features(x), 1).flatten(1)


class PositionalEncoding(nn.Module):

  def __init__(self, d, seq):
    super().__init__()
    pe = torch.zeros(seq, d)
    pos = torch.arange(seq, dtype=torch.float).unsqueeze(1)
    div = torch.exp(torch.arange(0, d, 2).float() * (-math.log(10000.0) / d))
    pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * div), torch.cos(pos * div)
    self.register_buffer("pos_enc", pe.unsqueeze(0))


class Decoder(nn.Module):

  def __init__(self, d, seq, mlp, heads, layers, ff):
    super().__init__()
    self.positional_encoding = PositionalEncoding(d, seq)
    self.sa_layer = nn.TransformerEncoderLayer(d, heads, ff, activation="gelu", batch_first=True, norm_first=True)
    self.sa_decoder = nn.TransformerEncoder(self.sa_layer, layers, enable_nested_tensor=False)
    dims = [seq * d, d] + list(mlp)
    self.output_layers = nn.ModuleList([nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:])])

  def forward(self, x, mask=None):
    x = self.sa_decoder(x + self.positional_encoding.pos_enc[:, :x.size(1)], mask=mask)
    x = x.reshape(x.shape[0], -1)
    for layer in self.output_layers:
      x = F.relu(layer(x))
    return x


class ViNT(nn.Module):
  """ViNT's forward with the 7-way classifier as `action_predictor.0`."""

  def __init__(self, context=1, width=1.0, d=512, heads=4, layers=4, ff=2048, mlp=(256, 128, 64, 32),
               late=False, actions=7, depth=1.0, image_size=224):
    super().__init__()
    self.context, self.late = context, late
    self.obs_encoder = EfficientNet(3, width, depth, image_size)
    self.goal_encoder = EfficientNet(3 if late else 6, width, depth, image_size)
    feat = self.obs_encoder._conv_head.out_channels
    self.compress_obs_enc, self.compress_goal_enc = nn.Linear(feat, d), nn.Linear(feat, d)
    self.decoder = Decoder(d, context + 2, mlp, heads, layers, ff)
    self.dist_predictor = nn.Sequential(nn.Linear(mlp[-1], 1))
    self.action_predictor = nn.Sequential(nn.Linear(mlp[-1], actions))

  def forward(self, obs, goal, mask=None):
    """obs (B, 3(P+1), H, W) frames stacked oldest first, goal (B, 3, H, W)."""
    g = goal if self.late else torch.cat([obs[:, 3 * self.context:], goal], 1)
    g = self.compress_goal_enc(pooled(self.goal_encoder, g)).unsqueeze(1)
    frames = torch.cat(torch.split(obs, 3, dim=1), 0)   # time-major batch, as ViNT
    o = self.compress_obs_enc(pooled(self.obs_encoder, frames))
    o = o.reshape(self.context + 1, -1, o.shape[-1]).transpose(0, 1)
    return self.action_predictor(self.decoder(torch.cat([o, g], 1), mask))


def mobilenet_features(in_channels, width=1.0):
  """torchvision's MobileNetV2 `features` Sequential (names `0.0.weight`, `1.conv.0.0.weight`, ...)."""
  def cna(cin, cout, k=3, s=1, groups=1):
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, (k - 1) // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU6())

  class Inverted(nn.Module):
    def __init__(self, cin, cout, s, t):
      super().__init__()
      hid = int(round(cin * t))
      layers = [cna(cin, hid, 1)] if t != 1 else []
      layers += [cna(hid, hid, 3, s, hid), nn.Conv2d(hid, cout, 1, bias=False), nn.BatchNorm2d(cout)]
      self.conv, self.skip = nn.Sequential(*layers), s == 1 and cin == cout

    def forward(self, x):
      return x + self.conv(x) if self.skip else self.conv(x)

  c = round_filters(32, width)
  feats = [cna(in_channels, c, 3, 2)]
  for t, ch, n, s in ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1),
                      (6, 160, 3, 2), (6, 320, 1, 1)):
    o = round_filters(ch, width)
    for i in range(n):
      feats.append(Inverted(c, o, s if i == 0 else 1, t))
      c = o
  feats.append(cna(c, round_filters(1280, max(1.0, width)), 1))
  return nn.Sequential(*feats)


class GNM(nn.Module):

  def __init__(self, context=1, width=1.0, obs_enc=1024, goal_hidden=1024, goal_enc=1024, hidden=(256, 32),
               actions=7):
    super().__init__()
    self.obs_mobilenet = mobilenet_features(3 * (context + 1), width)
    self.goal_mobilenet = mobilenet_features(3 * (context + 2), width)
    feat = self.obs_mobilenet[-1][0].out_channels
    self.compress_observation = nn.Sequential(nn.Linear(feat, obs_enc), nn.ReLU())
    self.compress_goal = nn.Sequential(nn.Linear(feat, goal_hidden), nn.ReLU(), nn.Linear(goal_hidden, goal_enc),
                                       nn.ReLU())
    dims = [obs_enc + goal_enc] + list(hidden)
    layers = []
    for a, b in zip(dims[:-1], dims[1:]):
      layers += [nn.Linear(a, b), nn.ReLU()]
    self.linear_layers = nn.Sequential(*layers)
    self.dist_predictor = nn.Sequential(nn.Linear(hidden[-1], 1))
    self.action_predictor = nn.Sequential(nn.Linear(hidden[-1], actions))

  def forward(self, obs, goal):
    o = self.compress_observation(F.adaptive_avg_pool2d(self.obs_mobilenet(obs), 1).flatten(1))
    g = F.adaptive_avg_pool2d(self.goal_mobilenet(torch.cat([obs, goal], 1)), 1).flatten(1)
    return self.action_predictor(self.linear_layers(torch.cat([o, self.compress_goal(g)], 1)))


def randomize_batchnorm(module, seed=0):
  """Non-trivial BN statistics and affine parameters. Enough for one block; a whole untrained network needs
  `calibrate_batchnorm`, or its signal fades before the output."""
  gen = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for m in module.modules():
      if isinstance(m, nn.BatchNorm2d):
        c = m.num_features
        m.running_mean.copy_(0.1 * torch.randn(c, generator=gen))
        m.running_var.copy_(0.5 + torch.rand(c, generator=gen))
        m.weight.copy_(0.5 + torch.rand(c, generator=gen))
        m.bias.copy_(0.1 * torch.randn(c, generator=gen))
  return module


def calibrate_batchnorm(module, *inputs, seed=0):
  """Random BN affine parameters, and running statistics measured on `inputs` (one pass in training mode with a
  cumulative average); returns the module in eval mode. Made-up statistics let the signal of an untrained network
  fade block by block until every input gives the same output to ~1e-8, and a parity test on that cannot see a
  wrong conv mapping; measured ones keep every layer's output normalised."""
  randomize_batchnorm(module, seed)
  for m in module.modules():
    if isinstance(m, nn.BatchNorm2d):
      m.reset_running_stats()
      m.momentum = None   # cumulative average: after one batch, exactly its statistics
  with torch.no_grad():
    module.train()(*inputs)
  for m in module.modules():
    if isinstance(m, nn.BatchNorm2d):
      m.momentum = 0.01
  return module.eval()
