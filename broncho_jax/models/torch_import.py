"""Import of ViNT and GNM PyTorch weights (robodhruv/visualnav-transformer's state_dict layout) into our modules,
and of efficientnet_pytorch's EfficientNet (ViNT's encoders) on its own (`import_efficientnet`).

What is converted, and how:
- convs: NCHW/OIHW -> NHWC/HWIO; 1x1 convs (O, I, 1, 1) -> dot kernels (I, O); depthwise (C, 1, k, k) -> (k, k, C);
  squeeze-excite 1x1 convs with bias -> Linear;
- BatchNorm: weight/bias/running_mean/running_var -> scale/bias/mean/var (num_batches_tracked is dropped);
  momentum is not in a state_dict: ours is the torch value converted (0.01 -> 0.99, 0.1 -> 0.9);
- nn.Linear (out, in) -> (in, out);
- the transformer: `self_attn.in_proj_weight` (3d, d) packs q, k, v row blocks -> our packed qkv kernel (d, 3d);
  norm1/norm2 (eps 1e-5), linear1/linear2, out_proj; ViNT's fixed positional buffer is copied as is;
- ignored on purpose: EfficientNet's `_fc` classifier and ViNT's `decoder.sa_layer` template layer (registered,
  never run), and the distance head. ViNT's waypoint head `action_predictor.0` is imported only when it already
  has the classifier's shape (num_actions, 32) -- otherwise our classifier keeps its fresh init (to be trained).

Padding: efficientnet_pytorch pads statically for 224x224, so `vint_config_from_state_dict` sets
`padding_size=(224, 224)`; with it our forward equals theirs at any input size (at 64x85 the final map is 2x2
instead of SAME's 2x3). GNM's torchvision MobileNetV2 pads symmetrically, which ours always does.

A released ViNT checkpoint pickles the whole torch module (under the key "model"), which needs their package
to unpickle and is not loaded here (only restricted, tensors-only unpickling is). If you trust the file,
convert it once in your own session where `vint_train` imports: load it with torch, take
`ckpt["model"].state_dict()`, and write it with `numpy.savez("vint.npz", **{k: v.numpy() ...})`; then
`load_state_dict("vint.npz")` here needs no torch at all.
"""
from __future__ import annotations

import dataclasses
import re
from typing import Any, Mapping

import jax
import numpy as np
from flax import nnx

from broncho_jax.models.efficientnet import ConvBN, EfficientNet, MBConv
from broncho_jax.models.gnm import GNM, GNMConfig
from broncho_jax.models.layers import Dense, LayerNorm
from broncho_jax.models.mobilenet import MobileNetV2
from broncho_jax.models.reactive import ActionHead, ReactiveAgent, ReactiveConfig

# Registered in the torch modules but never part of the forward we reproduce.
_IGNORED = (r"(^|\.)_fc\.", r"^decoder\.sa_layer\.", r"num_batches_tracked$", r"^dist_predictor\.")


@dataclasses.dataclass
class ImportReport:
  loaded: list[str] = dataclasses.field(default_factory=list)     # torch keys copied into the model
  ignored: list[str] = dataclasses.field(default_factory=list)    # known-unused torch keys
  unused: list[str] = dataclasses.field(default_factory=list)     # torch keys nothing consumed (strict: error)
  kept_init: list[str] = dataclasses.field(default_factory=list)  # our parameters left at their init


def to_numpy(state_dict: Mapping[str, Any]) -> dict[str, np.ndarray]:
  """torch tensors or arrays -> float32/int numpy arrays; strips DataParallel's `module.` prefix."""
  out = {}
  for key, value in state_dict.items():
    if hasattr(value, "detach"):
      value = value.detach().cpu().numpy()
    out[key[len("module."):] if key.startswith("module.") else key] = np.asarray(value)
  return out


def load_state_dict(path: str) -> dict[str, np.ndarray]:
  """A state_dict from `.npz` (no torch needed) or a torch file holding a state_dict or {"model": ...}."""
  if str(path).endswith(".npz"):
    with np.load(path) as data:
      return {k: data[k] for k in data.files}
  import torch  # optional: only for .pt/.pth files
  try:
    # weights_only: torch's restricted unpickler (tensors and plain containers), never arbitrary objects.
    ckpt = torch.load(path, map_location="cpu", weights_only=True)  # restricted unpickler
  except Exception as e:  # noqa: BLE001 - any refusal means the file holds more than tensors
    raise ValueError(f"{path}: not a plain state_dict (it pickles Python objects, e.g. a whole module); "
                     f"convert it once with the trusted code that wrote it, as this module's docstring shows, "
                     f"and load the .npz") from e
  if isinstance(ckpt, Mapping) and "model" in ckpt:
    ckpt = ckpt["model"]
  if hasattr(ckpt, "state_dict"):
    ckpt = ckpt.state_dict()
  return to_numpy(ckpt)


class _Copier:
  """Copies named torch arrays into NNX variables with a shape check, remembering what was consumed."""

  def __init__(self, sd: Mapping[str, np.ndarray]):
    self.sd, self.used = sd, set()

  def take(self, key: str) -> np.ndarray:
    if key not in self.sd:
      raise KeyError(f"state_dict has no {key!r}")
    self.used.add(key)
    return np.asarray(self.sd[key], np.float32)

  def put(self, var: nnx.Variable, value: np.ndarray, key: str) -> None:
    if tuple(var.shape) != value.shape:
      raise ValueError(f"{key}: torch shape {value.shape} -> ours {tuple(var.shape)} expected")
    var.set_value(jax.device_put(value))

  def conv_bn(self, conv: ConvBN, weight: str, bn: str) -> None:
    w = self.take(weight)
    if conv.kind == "full":
      w = w.transpose(2, 3, 1, 0)
    elif conv.kind == "pointwise":
      w = w[:, :, 0, 0].T
    else:
      w = w[:, 0].transpose(1, 2, 0)
    if conv.bn is None:
      raise ValueError("import into an unfolded model (fold BatchNorm after importing)")
    self.put(conv.kernel, w, weight)
    for ours, theirs in (("scale", "weight"), ("bias", "bias"), ("mean", "running_mean"), ("var", "running_var")):
      self.put(getattr(conv.bn, ours), self.take(f"{bn}.{theirs}"), f"{bn}.{theirs}")

  def linear(self, linear: Dense, prefix: str, from_conv: bool = False) -> None:
    w = self.take(prefix + ".weight")
    w = w[:, :, 0, 0] if from_conv else w
    self.put(linear.kernel, w.T, prefix + ".weight")
    self.put(linear.bias, self.take(prefix + ".bias"), prefix + ".bias")

  def layer_norm(self, norm: LayerNorm, prefix: str) -> None:
    self.put(norm.scale, self.take(prefix + ".weight"), prefix + ".weight")
    self.put(norm.bias, self.take(prefix + ".bias"), prefix + ".bias")

  def report(self, strict: bool, kept_init: list[str]) -> ImportReport:
    rep = ImportReport(loaded=sorted(self.used), kept_init=kept_init)
    for key in sorted(set(self.sd) - self.used):
      (rep.ignored if any(re.search(p, key) for p in _IGNORED) else rep.unused).append(key)
    if strict and rep.unused:
      raise ValueError(f"state_dict keys that map to nothing: {rep.unused[:8]}{' ...' if len(rep.unused) > 8 else ''}")
    return rep


def _mbconv(c: _Copier, block: MBConv, b: str) -> None:
  if block.expand is not None:
    c.conv_bn(block.expand, b + "_expand_conv.weight", b + "_bn0")
  c.conv_bn(block.dw, b + "_depthwise_conv.weight", b + "_bn1")
  c.linear(block.se_reduce, b + "_se_reduce", from_conv=True)
  c.linear(block.se_expand, b + "_se_expand", from_conv=True)
  c.conv_bn(block.project, b + "_project_conv.weight", b + "_bn2")


def _efficientnet(c: _Copier, enc: EfficientNet, p: str) -> None:
  c.conv_bn(enc.stem, p + "_conv_stem.weight", p + "_bn0")
  for i, block in enumerate(enc.blocks):
    _mbconv(c, block, f"{p}_blocks.{i}.")
  c.conv_bn(enc.head, p + "_conv_head.weight", p + "_bn1")


def _action_head(c: _Copier, head: ActionHead) -> list[str]:
  pos = c.take("decoder.positional_encoding.pos_enc")[0]
  c.put(head.positions, pos[:head.positions.shape[0]], "decoder.positional_encoding.pos_enc")
  for i, layer in enumerate(head.layers):
    p = f"decoder.sa_decoder.layers.{i}."
    c.put(layer.qkv.kernel, c.take(p + "self_attn.in_proj_weight").T, p + "self_attn.in_proj_weight")
    c.put(layer.qkv.bias, c.take(p + "self_attn.in_proj_bias"), p + "self_attn.in_proj_bias")
    c.linear(layer.out, p + "self_attn.out_proj")
    c.linear(layer.ff1, p + "linear1")
    c.linear(layer.ff2, p + "linear2")
    c.layer_norm(layer.norm1, p + "norm1")
    c.layer_norm(layer.norm2, p + "norm2")
  for i, linear in enumerate(head.mlp):
    c.linear(linear, f"decoder.output_layers.{i}")
  return ["head." + k for k in _classifier(c, head.logits)]


def import_mbconv(block: MBConv, sd: Mapping[str, Any], prefix: str = "") -> ImportReport:
  """One efficientnet_pytorch MBConvBlock (keys `{prefix}_expand_conv.weight`, ...) into `block`."""
  c = _Copier(to_numpy(sd))
  _mbconv(c, block, prefix)
  return c.report(strict=False, kept_init=[])


def import_efficientnet(encoder: EfficientNet, sd: Mapping[str, Any], prefix: str = "",
                        strict: bool = True) -> ImportReport:
  """An efficientnet_pytorch `EfficientNet` (what ViNT's encoders are, `EfficientNet.from_name(...)`; keys
  `{prefix}_conv_stem.weight`, `{prefix}_blocks.N.*`, `{prefix}_conv_head.weight`) into `encoder`; its `_fc`
  classifier is ignored. Build `encoder` with `padding_size=(224, 224)` for the library's static pads."""
  c = _Copier(to_numpy(sd))
  _efficientnet(c, encoder, prefix)
  return c.report(strict, [])


def import_action_head(head: ActionHead, sd: Mapping[str, Any], strict: bool = False) -> ImportReport:
  """ViNT's `decoder.*` (positions, transformer layers, output MLP) and, if shaped so, the classifier."""
  c = _Copier(to_numpy(sd))
  kept = _action_head(c, head)
  return c.report(strict, kept)


def _mobilenet(c: _Copier, enc: MobileNetV2, p: str) -> None:
  c.conv_bn(enc.stem, p + "0.0.weight", p + "0.1")
  for i, block in enumerate(enc.blocks, start=1):
    b = f"{p}{i}.conv."
    j = 0
    if block.expand is not None:     # torchvision: [expand CNA], dw CNA, project conv, project BN
      c.conv_bn(block.expand, b + "0.0.weight", b + "0.1")
      j = 1
    c.conv_bn(block.dw, f"{b}{j}.0.weight", f"{b}{j}.1")
    c.conv_bn(block.project, f"{b}{j + 1}.weight", f"{b}{j + 2}")
  c.conv_bn(enc.head, f"{p}{len(enc.blocks) + 1}.0.weight", f"{p}{len(enc.blocks) + 1}.1")


def _classifier(c: _Copier, logits: Dense) -> list[str]:
  """ViNT/GNM's `action_predictor.0` becomes our classifier only if it already is one (shape (A, 32))."""
  key = "action_predictor.0.weight"
  if key in c.sd and c.sd[key].shape == tuple(logits.kernel.shape)[::-1]:
    c.linear(logits, "action_predictor.0")
    return []
  if key in c.sd:   # the waypoint head (len_traj_pred * 4, 32): not an action classifier
    c.used.update({key, "action_predictor.0.bias"})
  return ["logits"]


def vint_config_from_state_dict(sd: Mapping[str, np.ndarray], **overrides: Any) -> ReactiveConfig:
  """The ReactiveConfig a ViNT state_dict implies (heads cannot be read from weights: default 4, ViNT's release)."""
  d = sd["compress_obs_enc.weight"].shape[0]
  seq = sd["decoder.output_layers.0.weight"].shape[1] // d
  layers = len({k.split(".")[3] for k in sd if k.startswith("decoder.sa_decoder.layers.")})
  mlp = tuple(sd[f"decoder.output_layers.{i}.weight"].shape[0]
              for i in range(1, len({k.split(".")[2] for k in sd if k.startswith("decoder.output_layers.")})))
  kw = dict(context_size=seq - 2, d_model=d, num_layers=layers, mlp_dims=mlp,
            ff_dim=sd["decoder.sa_decoder.layers.0.linear1.weight"].shape[0],
            fusion="early" if sd["goal_encoder._conv_stem.weight"].shape[1] == 6 else "late",
            padding_size=(224, 224))
  return ReactiveConfig(**{**kw, **overrides})


def import_vint(model: ReactiveAgent, sd: Mapping[str, Any], strict: bool = True) -> ImportReport:
  """Copies a ViNT state_dict into `model` (in place); returns what was loaded, ignored and left at init."""
  c = _Copier(to_numpy(sd))
  _efficientnet(c, model.obs_encoder, "obs_encoder.")
  _efficientnet(c, model.goal_encoder, "goal_encoder.")
  c.linear(model.obs_proj, "compress_obs_enc")
  c.linear(model.goal_proj, "compress_goal_enc")
  return c.report(strict, _action_head(c, model.head))


def gnm_config_from_state_dict(sd: Mapping[str, np.ndarray], **overrides: Any) -> GNMConfig:
  hidden = tuple(sd[k].shape[0] for k in sorted(
      (k for k in sd if re.fullmatch(r"linear_layers\.\d+\.weight", k)), key=lambda k: int(k.split(".")[1])))
  kw = dict(context_size=sd["obs_mobilenet.0.0.weight"].shape[1] // 3 - 1,
            obs_encoding=sd["compress_observation.0.weight"].shape[0],
            goal_hidden=sd["compress_goal.0.weight"].shape[0], goal_encoding=sd["compress_goal.2.weight"].shape[0],
            hidden=hidden)
  return GNMConfig(**{**kw, **overrides})


def import_gnm(model: GNM, sd: Mapping[str, Any], strict: bool = True) -> ImportReport:
  c = _Copier(to_numpy(sd))
  _mobilenet(c, model.obs_encoder, "obs_mobilenet.")
  _mobilenet(c, model.goal_encoder, "goal_mobilenet.")
  c.linear(model.obs_proj, "compress_observation.0")
  c.linear(model.goal_proj1, "compress_goal.0")
  c.linear(model.goal_proj2, "compress_goal.2")
  for i, linear in enumerate(model.mlp):
    c.linear(linear, f"linear_layers.{2 * i}")
  return c.report(strict, _classifier(c, model.logits))
