"""The process allocator (broncho_jax/allocator.py): mimalloc preloaded once, opt-out honoured, no re-exec loop,
and the reason it exists: under glibc every XLA:CPU execution faults its large buffers in afresh."""
import json
import os
import subprocess
import sys

import pytest

from broncho_jax import allocator

needs_mimalloc = pytest.mark.skipif(allocator.mimalloc_path() is None, reason="cmeel-mimalloc not installed")

# A child that runs one 64 MB elementwise op a few times and reports its page faults and loaded allocator.
_CHILD = r"""
import json, resource, jax, jax.numpy as jnp
from broncho_jax import allocator
f = jax.jit(lambda x: x * 1.5 + 1.0)
x = jnp.ones((16 * 1024 * 1024,), jnp.float32)
f(x).block_until_ready()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
  f(x).block_until_ready()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
maps = open("/proc/self/maps").read()
print(json.dumps({"faults": faults, "mimalloc_mapped": "libmimalloc" in maps, "current": allocator.current()}))
"""


def _clean_env(**extra: str) -> dict[str, str]:
  env = {k: v for k, v in os.environ.items()
         if k not in ("LD_PRELOAD", "GLIBC_TUNABLES", allocator.ENV_ACTIVE, allocator.ENV_CHOICE)}
  env.update(extra)
  return env


def _run_child(env: dict[str, str], via_allocator: bool) -> dict:
  cmd = [sys.executable, "-c", _CHILD]
  if via_allocator:
    cmd = [sys.executable, "-m", "broncho_jax.allocator"] + cmd
  out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  return json.loads(out.stdout.strip().splitlines()[-1])


def test_opt_out_and_already_set_up_change_nothing():
  assert allocator.allocator_env(_clean_env(BRONCHO_ALLOCATOR="system")) is None
  assert allocator.allocator_env(_clean_env(BRONCHO_ALLOCATOR_ACTIVE="1")) is None


@needs_mimalloc
def test_env_preloads_mimalloc_once_and_keeps_other_preloads():
  env = allocator.allocator_env(_clean_env(LD_PRELOAD="/some/other.so"))
  assert env["LD_PRELOAD"].split(":") == [allocator.mimalloc_path(), "/some/other.so"]
  assert allocator.allocator_env(env) is None   # the re-executed process does not re-execute again


@needs_mimalloc
def test_mimalloc_child_is_preloaded_and_stops_the_page_fault_storm():
  """glibc: each execution mmaps its 64 MB output afresh (~16k faults each); mimalloc reuses the pages."""
  glibc = _run_child(_clean_env(BRONCHO_ALLOCATOR="system"), via_allocator=True)
  mim = _run_child(_clean_env(), via_allocator=True)
  assert glibc["current"] == "glibc" and not glibc["mimalloc_mapped"]
  assert mim["current"] == "mimalloc" and mim["mimalloc_mapped"]
  assert glibc["faults"] > 5 * 16384 * 0.5, glibc   # at least half a fault per 4 KiB page of 5 outputs
  assert mim["faults"] * 10 < glibc["faults"], (mim, glibc)


def test_cli_main_reexecutes_only_for_a_real_command_line(monkeypatch):
  from broncho_jax import cli
  calls = []
  monkeypatch.setattr(allocator, "reexec_with_allocator", lambda module, argv: calls.append((module, argv)))
  monkeypatch.setattr(sys, "argv", ["broncho", "bench", "--help"])
  with pytest.raises(SystemExit):
    cli.main()                         # argv from the command line: re-exec first (patched out), then --help
  assert calls == [("broncho_jax.cli", ["bench", "--help"])]
  with pytest.raises(SystemExit):
    cli.main(["bench", "--help"])      # a call from Python (tests, notebooks) leaves the process alone
  assert len(calls) == 1


def test_reexec_lands_on_the_allocator():
  """The process `reexec_with_allocator` replaces itself with runs on mimalloc (or glibc's hugetlb fallback)."""
  code = ("import sys; from broncho_jax import allocator; "
          "allocator.reexec_with_allocator('broncho_jax.allocator', "
          "[sys.executable, '-c', 'from broncho_jax import allocator; print(allocator.current())']); "
          "print('not re-executed')")
  out = subprocess.run([sys.executable, "-c", code], env=_clean_env(), capture_output=True, text=True, timeout=120)
  expected = "mimalloc" if allocator.mimalloc_path() else "glibc-hugetlb"
  assert out.stdout.strip() == expected, out.stderr[-2000:]
