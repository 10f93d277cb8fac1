"""host_memory: with the settings applied, a repeated jitted call reuses its output pages, and
the program that asks for huge pages runs again on them."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from nocsformer_jax import host_memory

REPO = pathlib.Path(__file__).resolve().parents[1]

# Fresh interpreter per case: the settings only act before JAX starts its CPU client.
_PROBE = """
import json, resource, sys
from nocsformer_jax import host_memory
status = host_memory.maybe_reuse_freed_memory(sys.argv[1])
import jax, jax.numpy as jnp
x = jnp.ones((24, 1024, 1024), jnp.float32)  # 96 MiB: above glibc's mmap threshold (32 MiB).
double = jax.jit(lambda a: a * 2)
jax.block_until_ready(double(x))
faults = []
for _ in range(40):
  before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
  y = jax.block_until_ready(double(x))
  faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
  del y
late = host_memory.reuse_freed_memory()
print(json.dumps({"status": status, "faults": faults, "pages": x.nbytes // 4096, "late": late}))
"""


def _probe(mode):
  proc = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True,
                        timeout=120, cwd=REPO, env={**os.environ, "JAX_PLATFORMS": "cpu"})
  assert proc.returncode == 0, proc.stderr[-3000:]
  return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="glibc malloc settings are Linux-only")
def test_reused_buffers_do_not_fault_pages_in_again():
  default, tuned = _probe("off"), _probe("auto")
  assert default["status"] == host_memory.OFF and tuned["status"] == host_memory.APPLIED
  # Default glibc: every call maps its 96 MiB output anew, one fault per 4 KiB page.
  assert min(default["faults"]) > default["pages"] // 2, default
  # Tuned: the heap grows (faulting) until it holds the working set: the input,
  # the outputs still being freed, and room for the alignment of the next one.
  # Later, other threads' small allocations can split a freed block and the heap
  # grows again, in bursts. On a 2-core machine with 3 CPU-bound processes beside
  # it, 30-34 of the 40 calls were fault-free (6 runs); default glibc: none.
  fault_free = sum(f < tuned["pages"] // 50 for f in tuned["faults"])
  assert fault_free >= 15 and sum(tuned["faults"]) <= 25 * tuned["pages"], tuned
  # After JAX has started, the call says it is too late instead of half-applying.
  assert tuned["late"] == default["late"] == host_memory.TOO_LATE


def test_modes(monkeypatch):
  with pytest.raises(ValueError, match="host malloc mode"):
    host_memory.maybe_reuse_freed_memory("always")
  assert host_memory.maybe_reuse_freed_memory("off") == host_memory.OFF
  monkeypatch.setenv("JAX_PLATFORMS", "cuda")
  assert host_memory.accelerator_plugin_installed()
  assert host_memory.maybe_reuse_freed_memory("auto") == host_memory.SKIPPED_ACCELERATOR
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  assert not host_memory.accelerator_plugin_installed()


# -- Huge pages ------------------------------------------------------------------------

_GLIBC = ("glibc", "2.36")


def test_huge_pages_are_asked_for_where_glibc_and_the_kernel_have_them(monkeypatch):
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  env, status = host_memory.huge_pages_environment("on", {"PATH": "/bin"}, _GLIBC, "madvise")
  assert env == {"PATH": "/bin", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"} and status == ""
  # Other tunables are kept, the new one appended.
  env, _ = host_memory.huge_pages_environment(
      "auto", {"GLIBC_TUNABLES": "glibc.malloc.tcache_count=0"}, _GLIBC, "always")
  assert env["GLIBC_TUNABLES"] == "glibc.malloc.tcache_count=0:glibc.malloc.hugetlb=1"
  for libc, thp, why in ((_GLIBC, "never", host_memory.NO_THP),
                         (_GLIBC, None, host_memory.NO_THP),
                         (("glibc", "2.34"), "madvise", host_memory.GLIBC_TOO_OLD),
                         (("", ""), "madvise", host_memory.NOT_GLIBC)):
    assert host_memory.huge_pages_environment("on", {}, libc, thp) == (None, why)
  assert host_memory.huge_pages_environment("off", {}, _GLIBC, "madvise") == (
      None, host_memory.OFF)
  monkeypatch.setenv("JAX_PLATFORMS", "cuda")
  assert host_memory.huge_pages_environment("auto", {}, _GLIBC, "madvise") == (
      None, host_memory.SKIPPED_ACCELERATOR)
  with pytest.raises(ValueError, match="huge pages mode"):
    host_memory.huge_pages_environment("yes", {}, _GLIBC, "madvise")


def test_a_tunable_already_set_is_left_alone():
  # The re-executed process sees its own setting: no second execution, status applied.
  assert host_memory.huge_pages_environment(
      "on", {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, _GLIBC, "madvise") == (
          None, host_memory.HUGE_PAGES_APPLIED)
  # A user's own choice wins, even over "on".
  assert host_memory.huge_pages_environment(
      "on", {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=0"}, _GLIBC,
      "madvise") == (None, host_memory.HUGE_PAGES_SET_OUTSIDE)


def test_the_kernels_thp_mode_is_the_bracketed_word(tmp_path):
  enabled = tmp_path / "enabled"
  enabled.write_text("always [madvise] never\n")
  assert host_memory.transparent_huge_pages_mode(enabled) == "madvise"
  enabled.write_text("[never]\n")
  assert host_memory.transparent_huge_pages_mode(enabled) == "never"
  assert host_memory.transparent_huge_pages_mode(tmp_path / "absent") is None


# The program executes itself again (same PID, same arguments) with the tunable set, and a
# fresh 64 MiB buffer then faults in 2 MiB pages instead of 4 KiB ones.
_EXEC_PROBE = """
import ctypes, json, os, resource, sys
from nocsformer_jax import host_memory
status = host_memory.exec_with_huge_pages(sys.argv[1])
# glibc's malloc itself, as XLA:CPU calls it (NumPy asks for huge pages on its own).
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
buffer = libc.malloc(64 * 2**20)
ctypes.memset(buffer, 1, 64 * 2**20)  # Every page written.
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"status": status, "pid": os.getpid(), "argv": sys.argv[1:], "faults": faults,
                  "tunables": os.environ.get("GLIBC_TUNABLES")}))
"""


def _exec_probe(mode):
  env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
  proc = subprocess.Popen([sys.executable, "-c", _EXEC_PROBE, mode], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, cwd=REPO,
                          env={**env, "JAX_PLATFORMS": "cpu"})
  out, err = proc.communicate(timeout=120)
  assert proc.returncode == 0, err[-3000:]
  return proc.pid, json.loads(out.strip().splitlines()[-1])


@pytest.mark.skipif(
    host_memory.huge_pages_environment_here("on", {})[0] is None,
    reason="needs glibc 2.35+ and transparent huge pages (madvise or always)")
def test_the_program_runs_again_on_huge_pages():
  pid, tuned = _exec_probe("on")
  assert tuned["status"] == host_memory.HUGE_PAGES_APPLIED
  assert tuned["pid"] == pid and tuned["argv"] == ["on"]  # The same process and command line.
  assert tuned["tunables"] == "glibc.malloc.hugetlb=1"
  _, default = _exec_probe("off")
  assert default["status"] == host_memory.OFF and default["tunables"] is None
  pages = 64 * 2**20 // 4096
  # Default: one fault per 4 KiB page. Huge pages: one per 2 MiB where the kernel has a free
  # huge page (it falls back to 4 KiB pages where it has none: a quarter is allowed).
  assert default["faults"] > pages // 2, default
  assert tuned["faults"] < pages // 4, tuned
