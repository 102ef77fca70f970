"""The thin runtime imports broncho_jax.agents: it must not pull in any training-side library."""
import json
import subprocess
import sys

FORBIDDEN = ("flax", "optax", "orbax", "grain", "tensorflow_datasets")

SCRIPT = """
import json, sys
import numpy as np
import broncho_jax.agents as agents
from broncho_jax.agents import consensus, llm, preop, providers, strategic
# Exercise the lazily imported paths too (PNG encoding, provider request bodies, the simulated provider).
img = np.zeros((4, 4, 3), np.uint8)
providers.GeminiProvider("g").request_body("s", "u", [img])
providers.OpenAIChatProvider("http://127.0.0.1:1", "m").request_body("s", "u", [img])
agents.SimulatedProvider(lambda: [0] * 5).complete("s", "u", [img], 1.0)
agents.parse_plan('{"actions": ["Up", "Up", "Up", "Up", "Up"], "reasoning": "r"}')
print(json.dumps(sorted(m.split(".")[0] for m in sys.modules)))
"""


def test_agents_import_without_training_libraries():
  out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120, check=True)
  loaded = set(json.loads(out.stdout.strip().splitlines()[-1]))
  assert "broncho_jax" in loaded and "numpy" in loaded
  assert not loaded & set(FORBIDDEN), sorted(loaded & set(FORBIDDEN))
