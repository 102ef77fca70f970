from broncho_jax.metrics.ssim import ssim
