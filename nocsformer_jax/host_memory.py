"""glibc malloc settings: XLA:CPU reuses its buffers, or gets them in 2 MiB pages, not 4 KiB.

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

Huge pages, the other setting (`exec_with_huge_pages`): glibc 2.35+ can ask the
kernel for transparent huge pages on all the memory malloc maps
(`GLIBC_TUNABLES=glibc.malloc.hugetlb=1`; THP in `madvise` or `always` mode).
Each fault then brings in 2 MiB instead of 4 KiB. This suits a train step of
many mid-sized buffers that the single-arena reuse above serialises: the
synthetic train loop faulted ~10.5 M times in 200 steps with glibc's defaults
and ~0.55 M times with huge pages, its kernel time fell from ~25 s to ~12 s, and
it ran 1.11x the steps per second (medians of seven alternating runs; the main job
0.83-0.96x the wall time: bench/RESULTS.md, section 9). The
tunable is read when the process starts, so setting it means executing the
program again, in the same process (`os.execve` keeps the PID), with it in the
environment; children such as the dataset build inherit it.
"""

from collections.abc import Mapping
import ctypes
import importlib.metadata
import importlib.util
import os
import pathlib
import platform
import sys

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

# Huge pages (`exec_with_huge_pages`): the glibc tunable, and the statuses besides `OFF`,
# `NOT_GLIBC` and `SKIPPED_ACCELERATOR`.
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb"
_HUGE_PAGES_SETTING = HUGE_PAGES_TUNABLE + "=1"
HUGE_PAGES_APPLIED = "applied: " + _HUGE_PAGES_SETTING
HUGE_PAGES_SET_OUTSIDE = "left as the environment sets it"  # GLIBC_TUNABLES names it already.
GLIBC_TOO_OLD = "glibc older than 2.35 (no hugetlb tunable)"
NO_THP = "transparent huge pages unavailable"
NO_PROGRAM = "no program to execute again"
THP_ENABLED_FILE = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled")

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


def _libc() -> tuple[str, str]:
  """`(library, version)` of this process's C library, `("", "")` outside Linux."""
  return platform.libc_ver() if platform.system() == "Linux" else ("", "")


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
  if _libc()[0] != "glibc":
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


def transparent_huge_pages_mode(path: pathlib.Path = THP_ENABLED_FILE) -> str | None:
  """The kernel's THP mode (`always`, `madvise` or `never`: the bracketed word), or None."""
  try:
    text = path.read_text()
  except OSError:
    return None
  start, end = text.find("["), text.find("]")
  return text[start + 1:end] if 0 <= start < end else None


def huge_pages_environment(mode: str, environ: Mapping[str, str], libc: tuple[str, str],
                           thp_mode: str | None) -> tuple[dict[str, str] | None, str]:
  """`(environment to execute again with, or None; the status)` for huge-page mode `mode`.

  `mode` "on": wherever glibc and the kernel support it; "auto": the same, unless an
  accelerator backend is installed (its buffers are not malloc'ed); "off": never. A
  GLIBC_TUNABLES that already names the tunable (this process after the re-execution, or
  a user's own choice, `=0` included) is left as it is.
  """
  if mode not in MODES:
    raise ValueError(f"huge pages mode must be one of {MODES}, got {mode!r}")
  tunables = environ.get("GLIBC_TUNABLES", "")
  items = [item for item in tunables.split(":") if item]
  if HUGE_PAGES_TUNABLE in (item.split("=", 1)[0] for item in items):
    return None, HUGE_PAGES_APPLIED if _HUGE_PAGES_SETTING in items else HUGE_PAGES_SET_OUTSIDE
  if mode == "off":
    return None, OFF
  if libc[0] != "glibc":
    return None, NOT_GLIBC
  try:
    version = tuple(int(part) for part in libc[1].split(".")[:2])
  except ValueError:
    return None, GLIBC_TOO_OLD
  if version < (2, 35):
    return None, GLIBC_TOO_OLD
  if thp_mode not in ("always", "madvise"):
    return None, NO_THP
  if mode == "auto" and accelerator_plugin_installed():
    return None, SKIPPED_ACCELERATOR
  return {**environ, "GLIBC_TUNABLES": ":".join([*items, _HUGE_PAGES_SETTING])}, ""


def huge_pages_environment_here(mode: str, environ: Mapping[str, str]
                                ) -> tuple[dict[str, str] | None, str]:
  """`huge_pages_environment` with this host's C library and THP mode."""
  return huge_pages_environment(mode, environ, _libc(), transparent_huge_pages_mode())


def exec_with_huge_pages(mode: str) -> str:
  """Executes this program again with glibc's malloc on huge pages; returns why not.

  Returns only when nothing is to be done: the status (`HUGE_PAGES_APPLIED` in the
  re-executed process). Call it first thing in a program's entry point, never from a
  library call: the process image, and everything it holds, is replaced. The command line
  is the one this process started with (`sys.orig_argv`), so `python -m pkg.mod --flags`
  runs again as itself.
  """
  environment, status = huge_pages_environment_here(mode, os.environ)
  if environment is None:
    return status
  if not sys.executable or len(sys.orig_argv) < 2:
    return NO_PROGRAM
  sys.stdout.flush()
  sys.stderr.flush()
  os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], environment)
  raise AssertionError("os.execve returned")  # Unreachable: execve replaces the process.
