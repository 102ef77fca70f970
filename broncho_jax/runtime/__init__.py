"""The thin runtime: runs an exported bundle on a robot with numpy, jax, OpenCV and pyserial only.

Never imports flax, optax, orbax, grain or tensorflow_datasets (tests/runtime/test_import_hygiene.py
proves it in a fresh interpreter), so it installs with the `runtime` extra alone. Parts:
bundle (verify + load), frames (frame checks), cameras, robots / serial_robot (drivers), safety (limits,
watchdog, e-stop), recorder (episodes in the dataset format), loop (the control loop), teleop, run
(`run_bundle`, what `broncho run` calls).
"""
from broncho_jax.runtime.bundle import Bundle, BundleError, load_bundle
from broncho_jax.runtime.loop import ControlLoop, Decision, DecisionContext
from broncho_jax.runtime.run import run_bundle

__all__ = ["Bundle", "BundleError", "ControlLoop", "Decision", "DecisionContext", "load_bundle", "run_bundle"]
