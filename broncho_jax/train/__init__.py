"""The shared training core: every model family (reactive agent, GNM, CycleGAN, VAE, DiT) trains through it."""
