"""Shared fixtures: small trees and plans that keep CPU tests quick (compiles dominate, so share them)."""
import functools

import pytest

from broncho_jax.sim import airway_gen
from broncho_jax.sim.scene import scene_from_tree


@functools.lru_cache(maxsize=None)
def _phantom():
  return airway_gen.default_phantom()


@pytest.fixture(scope="session")
def phantom():
  return _phantom()


@pytest.fixture(scope="session")
def phantom_scene(phantom):
  return scene_from_tree(phantom)


@pytest.fixture(scope="session")
def small_tree():
  """The default phantom cut below generation 5: the same anatomy, a tenth of the branches."""
  return airway_gen.truncate_tree(_phantom(), 5)
