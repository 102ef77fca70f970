"""Surface appearance and camera response: the "real" look per domain and the clean "virtual" look.

Real style (what a bronchoscope sees): mucosa colour modulated by a solid 3-D texture, vessels as the
zero-crossing ridges of a sum of random plane waves (on the wall they draw branching, wavy lines), the
scope's headlight at the camera with inverse-power falloff, Blinn-Phong specular (half vector = view
direction since the light sits at the lens), vignetting and sensor noise. Virtual style (a CT virtual
bronchoscopy): one flat material, Lambert + ambient with a gentle depth falloff, no texture, no noise.

Every parameter is an array in `Appearance`, so domains are data (a seeded draw per domain and tree),
and a batch of different appearances could be vmapped.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from broncho_jax.sim.camera import Camera

_N_WAVES = 6


class Appearance(NamedTuple):
  base_rgb: jax.Array         # (3,) mucosa albedo
  mottle_rgb: jax.Array       # (3,) colour shift of the low-frequency mottling
  vessel_rgb: jax.Array       # (3,) vessel colour (multiplied in)
  vessel_strength: jax.Array  # () 0 = no vessels
  vessel_width: jax.Array     # () ridge half-width (texture units)
  wave_k: jax.Array           # (2, N, 3) wave vectors, 1/mm: [0] mottling, [1] vessels
  wave_phase: jax.Array       # (2, N)
  light_gain: jax.Array       # () headlight power
  falloff_mm: jax.Array       # () distance at which the light is unity
  falloff_exp: jax.Array      # () 2 = inverse square
  ambient: jax.Array          # ()
  specular: jax.Array         # ()
  shininess: jax.Array        # ()
  vignette: jax.Array         # () darkening at the image corner
  noise_std: jax.Array        # () sensor noise
  gamma: jax.Array            # () display gamma
  exposure_target: jax.Array  # () auto-exposure set point (mean linear brightness)


# Per-domain means (phantom: pale silicone, few painted vessels, glossy; ex vivo: darker, duller tissue;
# in vivo: red, vascular, wet). Draws jitter these per tree/seed.
_DOMAIN_BASE = {
    "phantom": dict(base=(0.95, 0.58, 0.48), mottle=(0.05, -0.02, -0.02), vessel=(0.70, 0.30, 0.30), vs=0.30,
                    spec=0.35, shin=40.0, gain=1.25, noise=0.01),
    "exvivo": dict(base=(0.85, 0.45, 0.40), mottle=(0.06, -0.04, -0.03), vessel=(0.55, 0.20, 0.22), vs=0.55,
                   spec=0.20, shin=25.0, gain=1.15, noise=0.015),
    "invivo": dict(base=(0.92, 0.42, 0.32), mottle=(0.08, -0.05, -0.04), vessel=(0.50, 0.15, 0.16), vs=0.75,
                   spec=0.45, shin=60.0, gain=1.20, noise=0.02),
}
DOMAINS = ("phantom", "phantom_synthetic", "exvivo", "invivo")


def appearance_for_domain(domain: str, seed: int = 0, jitter: float = 1.0) -> Appearance:
  """A seeded appearance draw of a domain's real style ("phantom_synthetic" looks as the phantom)."""
  if domain not in DOMAINS:
    raise ValueError(f"unknown domain {domain!r}; valid: {DOMAINS}")
  spec = _DOMAIN_BASE["phantom" if domain == "phantom_synthetic" else domain]
  rng = np.random.default_rng(np.random.SeedSequence([seed, sum(map(ord, domain))]))
  j = lambda scale: 1.0 + jitter * scale * rng.uniform(-1, 1)  # noqa: E731
  base = np.clip(np.asarray(spec["base"]) * np.array([j(0.06), j(0.08), j(0.08)]), 0, 1)
  # Mottling: wavelengths 6-20 mm; vessels: 2.5-8 mm (fine, on the scale of a segmental wall).
  k_mottle = _random_waves(rng, _N_WAVES, 1 / 20.0, 1 / 6.0)
  k_vessel = _random_waves(rng, _N_WAVES, 1 / 8.0, 1 / 2.5)
  return Appearance(
      base_rgb=jnp.asarray(base, jnp.float32),
      mottle_rgb=jnp.asarray(spec["mottle"], jnp.float32) * j(0.3),
      vessel_rgb=jnp.asarray(spec["vessel"], jnp.float32),
      vessel_strength=jnp.float32(spec["vs"] * j(0.2)),
      vessel_width=jnp.float32(0.09 * j(0.2)),
      wave_k=jnp.asarray(np.stack([k_mottle, k_vessel]), jnp.float32),
      wave_phase=jnp.asarray(rng.uniform(0, 2 * np.pi, (2, _N_WAVES)), jnp.float32),
      light_gain=jnp.float32(spec["gain"] * j(0.1)),
      falloff_mm=jnp.float32(14.0 * j(0.1)),
      falloff_exp=jnp.float32(3.0 * j(0.08)),
      ambient=jnp.float32(0.015),
      specular=jnp.float32(spec["spec"] * j(0.2)),
      shininess=jnp.float32(spec["shin"] * j(0.2)),
      vignette=jnp.float32(0.45 * j(0.15)),
      noise_std=jnp.float32(spec["noise"] * j(0.3)),
      gamma=jnp.float32(1.5),
      exposure_target=jnp.float32(0.55 * j(0.15)),
  )


def virtual_appearance() -> Appearance:
  """The fixed look of the virtual (CT-rendered) views; only a few fields are read by `shade_virtual`."""
  zeros = jnp.zeros((2, _N_WAVES, 3), jnp.float32)
  return Appearance(
      base_rgb=jnp.asarray([0.93, 0.70, 0.62], jnp.float32), mottle_rgb=jnp.zeros(3, jnp.float32),
      vessel_rgb=jnp.ones(3, jnp.float32), vessel_strength=jnp.float32(0.0), vessel_width=jnp.float32(0.1),
      wave_k=zeros, wave_phase=jnp.zeros((2, _N_WAVES), jnp.float32), light_gain=jnp.float32(1.0),
      falloff_mm=jnp.float32(16.0), falloff_exp=jnp.float32(2.4), ambient=jnp.float32(0.01),
      specular=jnp.float32(0.08), shininess=jnp.float32(12.0), vignette=jnp.float32(0.0),
      noise_std=jnp.float32(0.0), gamma=jnp.float32(1.6),
      exposure_target=jnp.float32(0.6))


def _random_waves(rng, n, k_min, k_max):
  v = rng.normal(size=(n, 3))
  v /= np.linalg.norm(v, axis=1, keepdims=True)
  return v * rng.uniform(k_min, k_max, (n, 1)) * 2 * np.pi


def _waves(k, phase, x):
  """Sum of plane waves normalised to roughly [-1, 1]: (P, 3) points -> (P,)."""
  return jnp.sum(jnp.sin(x @ k.T + phase), axis=-1) / jnp.sqrt(k.shape[0] / 2.0)


def _headlight(p: Appearance, t, n, dirs):
  cos_i = jnp.clip(jnp.sum(n * dirs, axis=-1), 0.0, 1.0)       # n points into tissue, rays out of the camera
  falloff = (p.falloff_mm / jnp.maximum(t, 1.0)) ** p.falloff_exp
  return cos_i, falloff


def shade_real(p: Appearance, t, x, n, dirs, *, far_mm: float):
  """Linear-light RGB (P, 3) of the textured, headlight-lit wall, tone-mapped to display values."""
  cos_i, falloff = _headlight(p, t, n, dirs)
  mottle = _waves(p.wave_k[0], p.wave_phase[0], x)
  ridge = jnp.abs(_waves(p.wave_k[1], p.wave_phase[1], x))
  # Vessels run only where the low-frequency mottling field is high: sparse, patchy networks rather than
  # contour lines over the whole wall.
  patch = jnp.clip(2.0 * mottle - 0.2, 0.0, 1.0)
  vessel = p.vessel_strength * patch * jnp.exp(-(ridge / p.vessel_width) ** 2)
  albedo = jnp.clip(p.base_rgb + mottle[:, None] * p.mottle_rgb, 0.0, 1.0)
  albedo = albedo * (1.0 - vessel[:, None] * (1.0 - p.vessel_rgb))
  diffuse = albedo * (cos_i * falloff)[:, None] * p.light_gain
  spec = p.specular * (cos_i ** p.shininess) * falloff
  linear = diffuse + spec[:, None] + p.ambient * albedo
  linear = jnp.where((t >= far_mm - 1e-3)[:, None], 0.0, linear)
  # Auto-exposure, as the scope camera's gain control: the mean brightness is pulled towards a set point,
  # so the wall near the tip is bright and the lumens ahead stay dark whatever the airway's size.
  return _tonemap(linear * _auto_exposure(linear, p.exposure_target), p.gamma)


def _auto_exposure(linear, target):
  # Metering weighted towards bright pixels (contraharmonic mean, sum L^2 / sum L): the near wall sets the
  # exposure, as in a scope camera, so deep lumens stay dark instead of being lifted to grey.
  lum = jnp.mean(linear, axis=-1)
  metered = jnp.sum(lum * lum) / (jnp.sum(lum) + 1e-6)
  return jnp.clip(target / (metered + 1e-4), 0.25, 8.0)


def shade_virtual(p: Appearance, t, x, n, dirs, *, far_mm: float):
  del x
  cos_i, falloff = _headlight(p, t, n, dirs)
  lit = p.base_rgb * (p.ambient + p.light_gain * (0.25 + 0.75 * cos_i) * falloff)[:, None]
  lit = lit + (p.specular * cos_i ** p.shininess * falloff)[:, None]
  lit = jnp.where((t >= far_mm - 1e-3)[:, None], 0.0, lit)
  return _tonemap(lit * _auto_exposure(lit, p.exposure_target), p.gamma)


def _tonemap(linear, gamma):
  # Soft shoulder so near walls saturate gracefully rather than clipping hard, as an auto-exposed camera does.
  return (linear / (1.0 + 0.6 * linear)) ** (1.0 / gamma)


def camera_effects(p: Appearance, image, key, camera: Camera):
  """Vignetting and sensor noise on an (H, W, 3) display image."""
  h, w = image.shape[:2]
  yy, xx = jnp.meshgrid((jnp.arange(h) + 0.5 - camera.cy) / (h / 2), (jnp.arange(w) + 0.5 - camera.cx) / (w / 2),
                        indexing="ij")
  r2 = (xx ** 2 + yy ** 2) / 2.0
  image = image * (1.0 - p.vignette * r2)[..., None]
  return image + p.noise_std * jax.random.normal(key, image.shape, image.dtype)
