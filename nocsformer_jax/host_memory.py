"""glibc malloc settings: XLA:CPU reuses its large buffers instead of faulting in fresh pages.

Why: every jitted call on the CPU backend allocates its outputs and its temp
arena anew. glibc serves allocations above 32 MB (and any allocation too large
for a worker thread's 64 MB arena) with a fresh `mmap` and unmaps them on
free, so each call touches brand-new pages: one page fault per 4 KiB, about
22 000 faults for a 90 MB buffer. Writing a (12, 1370, 1370) float32 tensor
then costs ~23 ms instead of ~7 ms, and the DINOv2 ViT-B forward at 896 px
ran 1.5x slower than with the buffers reused (bench/RESULTS.md, "Host
allocator").

`reuse_freed_memory()` makes every thread allocate from glibc's main heap
(`M_ARENA_MAX = 1`), never from `mmap` (`M_MMAP_MAX = 0`), and keeps up to
2 GiB of freed memory at the heap top (`M_TRIM_THRESHOLD`). A buffer freed by
one call is then usually handed to the next without new faults. Usually: the
heap first grows to the working set, and small allocations of other threads
can later split a freed block, so the heap grows again in bursts (30-34 of 40
calls of a 96 MiB op were fault-free on a loaded 2-core machine, none without
the settings; tests/host_memory_test.py). The price: the process keeps its
peak heap (freed memory is reused, not returned to the OS), and all threads
share one malloc arena. On GPU/TPU hosts the device buffers
are not malloc'ed, so there is nothing to gain there.

It must run before JAX creates its CPU client (the first computation or
`jax.devices()`): a thread that has already allocated keeps its arena. The
same settings can be given to any process from outside:

  GLIBC_TUNABLES=glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:\
glibc.malloc.trim_threshold=2147483647
"""

import ctypes
import importlib.metadata
import importlib.util
import os
import platform

# mallopt parameter numbers (glibc <malloc.h>).
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8
TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int: the largest value, 2 GiB.

MODES = ("auto", "on", "off")  # `maybe_reuse_freed_memory`; the CLIs' --host_malloc.
# Statuses the functions return (the CLIs log them, the benches store them).
APPLIED = "applied"
OFF = "off"
SKIPPED_ACCELERATOR = "skipped: accelerator"
NOT_GLIBC = "not glibc"
TOO_LATE = "too late: JAX backends already initialised"
REJECTED = "rejected by mallopt"

_ACCELERATOR_MODULES = ("libtpu", "jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin",
                        "jax_rocm7_plugin")


def accelerator_plugin_installed() -> bool:
  """Whether JAX may find a GPU/TPU backend (`JAX_PLATFORMS`, plugins); does not start JAX."""
  platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
  if platforms:
    return platforms != "cpu"
  if any(importlib.util.find_spec(name) is not None for name in _ACCELERATOR_MODULES):
    return True
  return bool(list(importlib.metadata.entry_points(group="jax_plugins")))


def _jax_backends_initialized() -> bool:
  try:
    from jax._src import xla_bridge  # pylint: disable=g-import-not-at-top
  except ImportError:
    return False
  return bool(xla_bridge.backends_are_initialized())


def reuse_freed_memory() -> str:
  """Applies the malloc settings of the module doc; returns `APPLIED` or why not.

  A no-op (with the reason returned) outside glibc, or once JAX's backends exist
  (too late to take effect for the threads that run XLA's computations).
  """
  if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
    return NOT_GLIBC
  if _jax_backends_initialized():
    return TOO_LATE
  libc = ctypes.CDLL(None)
  ok = all(libc.mallopt(param, value) == 1
           for param, value in ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0),
                                (_M_TRIM_THRESHOLD, TRIM_THRESHOLD)))
  return APPLIED if ok else REJECTED


def maybe_reuse_freed_memory(mode: str) -> str:
  """`mode` "on": apply; "off": do nothing; "auto": apply when no accelerator backend is installed.

  Returns the status (`reuse_freed_memory`'s, `OFF` or `SKIPPED_ACCELERATOR`).
  """
  if mode not in MODES:
    raise ValueError(f"host malloc mode must be one of {MODES}, got {mode!r}")
  if mode == "off":
    return OFF
  if mode == "auto" and accelerator_plugin_installed():
    return SKIPPED_ACCELERATOR
  return reuse_freed_memory()
