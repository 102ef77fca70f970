"""Runtime bundles: a trained run (and optionally the world-model critic) -> jax.export functions, `.npz` weights
and a hashed manifest (docs/bundle_format.md). Rank 4 of docs/architecture.md: imports train (to restore runs),
agents and models; the runtime never imports this package.
  bundle_writer -- BundleWriter, export_bundle (the policy step), split_weights
  critic        -- building the critic from models, configs or runs; its export into a bundle
"""
from __future__ import annotations

from broncho_jax.export.bundle_writer import BundleWriter, export_bundle, split_weights

__all__ = ["BundleWriter", "export_bundle", "split_weights"]
