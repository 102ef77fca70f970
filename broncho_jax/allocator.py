"""The process's memory allocator: mimalloc under XLA:CPU instead of glibc's malloc.

Why. XLA:CPU allocates the buffers of every execution afresh and frees them at its end. glibc serves each
request above its mmap threshold (32 MB at most) with a fresh mmap and returns it with munmap, so every train
step faulted its working set in again page by page: at `paper` size, batch 32, on this 2-core VM one step took
~287,000 minor page faults and ~1.0 s of kernel time (1.9 s wall), and an elementwise op over a 34 MB
activation ran at 3 GB/s (22.6 ms; 3.7 ms once the pages stay mapped). mimalloc keeps freed memory mapped and
reuses it: ~5,000 faults, 0.02-0.05 s kernel time, 15.7-16.6 -> 23-28 training samples/s in the same
session (`broncho bench policy` reports which allocator ran). glibc's `glibc.malloc.hugetlb=1` tunable
(transparent huge pages) recovered less of it (23 samples/s at best) and is the fallback when the mimalloc
wheel is missing.

How. An allocator must be in place before the process starts, so `broncho` re-executes itself once with
`LD_PRELOAD` set (`reexec_with_allocator`); `python -m broncho_jax.allocator CMD...` runs any command
that way (the test target uses it). `BRONCHO_ALLOCATOR=system` keeps glibc untouched.
"""
from __future__ import annotations

import importlib.metadata
import os
import sys

ENV_CHOICE = "BRONCHO_ALLOCATOR"        # "mimalloc" (default) or "system"
ENV_ACTIVE = "BRONCHO_ALLOCATOR_ACTIVE"  # set in the re-executed process so it never re-executes again
HUGETLB_TUNABLE = "glibc.malloc.hugetlb=1"


def mimalloc_path() -> str | None:
  """The shared library of the `cmeel-mimalloc` wheel, or None when it is not installed (or not Linux)."""
  if not sys.platform.startswith("linux"):
    return None
  try:
    dist = importlib.metadata.distribution("cmeel-mimalloc")
  except importlib.metadata.PackageNotFoundError:
    return None
  for f in dist.files or ():
    if str(f).endswith("lib/libmimalloc.so"):
      path = str(dist.locate_file(f))
      return path if os.path.exists(path) else None
  return None


def current(env: dict[str, str] | None = None) -> str:
  """The allocator a process with `env` (default: this one) runs on: "mimalloc", "glibc-hugetlb" or "glibc"."""
  env = os.environ if env is None else env
  if "mimalloc" in env.get("LD_PRELOAD", ""):
    return "mimalloc"
  if HUGETLB_TUNABLE in env.get("GLIBC_TUNABLES", ""):
    return "glibc-hugetlb"
  return "glibc"


def allocator_env(env: dict[str, str] | None = None) -> dict[str, str] | None:
  """`env` (default os.environ) with the allocator preloaded, or None when nothing is to change
  (opted out, not Linux, or already set up)."""
  env = dict(os.environ if env is None else env)
  if env.get(ENV_CHOICE, "mimalloc") == "system" or env.get(ENV_ACTIVE) or not sys.platform.startswith("linux"):
    return None
  if current(env) != "glibc":
    return None
  env[ENV_ACTIVE] = "1"
  lib = mimalloc_path()
  if lib is not None:
    env["LD_PRELOAD"] = ":".join(p for p in (lib, env.get("LD_PRELOAD", "")) if p)
  else:
    env["GLIBC_TUNABLES"] = ":".join(p for p in (env.get("GLIBC_TUNABLES", ""), HUGETLB_TUNABLE) if p)
  return env


def reexec_with_allocator(module: str, argv: list[str]) -> None:
  """Replaces this process by `python -m module argv...` with the allocator preloaded; returns (doing
  nothing) when no change is needed. Call it before any work starts: nothing of this process survives."""
  env = allocator_env()
  if env is None:
    return
  sys.stdout.flush()
  sys.stderr.flush()
  try:
    os.execve(sys.executable, [sys.executable, "-m", module, *argv], env)
  except OSError as e:   # e.g. an interpreter that cannot be re-run: carry on, slower, on glibc
    print(f"broncho: could not re-execute with {env.get('LD_PRELOAD') or env.get('GLIBC_TUNABLES')} ({e}); "
          "running on the system allocator", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
  """`python -m broncho_jax.allocator CMD [ARGS...]`: runs CMD with the allocator preloaded."""
  argv = sys.argv[1:] if argv is None else argv
  if not argv:
    print(f"usage: python -m broncho_jax.allocator CMD [ARGS...]  (this process: {current()}, "
          f"mimalloc: {mimalloc_path() or 'not installed'})", file=sys.stderr)
    return 2
  env = allocator_env() or dict(os.environ)
  sys.stdout.flush()
  os.execvpe(argv[0], argv, env)
  return 0   # not reached


if __name__ == "__main__":
  sys.exit(main())
