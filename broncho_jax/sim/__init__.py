from broncho_jax.sim.ssim import ssim
