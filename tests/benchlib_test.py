"""bench/benchlib.py's glibc malloc settings: with them a repeated jitted call reuses its output
pages, and a process started with the huge-pages tunable faults its memory in 2 MiB pages."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import benchlib  # pylint: disable=g-import-not-at-top,wrong-import-position

# Fresh interpreter per case: the settings only act before JAX starts its CPU client.
_REUSE_PROBE = """
import json, resource, sys
import benchlib
status = benchlib.apply_host_malloc(sys.argv[1])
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
late = benchlib.apply_host_malloc("on")
print(json.dumps({"status": status, "faults": faults, "pages": x.nbytes // 4096, "late": late}))
"""

# glibc's malloc itself, as XLA:CPU calls it (NumPy asks for huge pages on its own).
_FAULT_PROBE = """
import ctypes, json, resource
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
buffer = libc.malloc(64 * 2**20)
ctypes.memset(buffer, 1, 64 * 2**20)  # Every page written.
print(json.dumps({"faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _probe(script, *args, env=None):
  base = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
  proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True,
                        timeout=120, cwd=REPO / "bench",
                        env={**base, "JAX_PLATFORMS": "cpu", **(env or {})})
  assert proc.returncode == 0, proc.stderr[-3000:]
  return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="glibc malloc settings are Linux-only")
def test_reused_buffers_do_not_fault_pages_in_again():
  default, tuned = _probe(_REUSE_PROBE, "off"), _probe(_REUSE_PROBE, "auto")
  assert default["status"] == "off" and tuned["status"] == "applied"
  # Default glibc: every call maps its 96 MiB output anew, one fault per 4 KiB page.
  assert min(default["faults"]) > default["pages"] // 2, default
  # Tuned: the heap grows (faulting) until it holds the working set; later, other threads'
  # small allocations can split a freed block and the heap grows again, in bursts.
  fault_free = sum(f < tuned["pages"] // 50 for f in tuned["faults"])
  assert fault_free >= 15 and sum(tuned["faults"]) <= 25 * tuned["pages"], tuned
  # After JAX has started, the call says it is too late instead of half-applying.
  assert tuned["late"] == default["late"] == "too late: JAX backends already initialised"


def test_host_malloc_modes(monkeypatch):
  with pytest.raises(ValueError, match="host malloc mode"):
    benchlib.apply_host_malloc("always")
  assert benchlib.apply_host_malloc("off") == "off"
  monkeypatch.setenv("JAX_PLATFORMS", "cuda")
  assert benchlib.accelerator_plugin_installed()
  assert benchlib.apply_host_malloc("auto") == "skipped: accelerator"
  monkeypatch.setenv("JAX_PLATFORMS", "cpu")
  assert not benchlib.accelerator_plugin_installed()


def test_huge_pages_need_glibc_2_35_and_transparent_huge_pages(tmp_path):
  glibc = ("glibc", "2.36")
  assert benchlib.huge_pages_unsupported(glibc, "madvise") == ""
  assert benchlib.huge_pages_unsupported(glibc, "always") == ""
  assert "transparent huge pages" in benchlib.huge_pages_unsupported(glibc, "never")
  assert "transparent huge pages" in benchlib.huge_pages_unsupported(glibc, None)
  assert "2.35" in benchlib.huge_pages_unsupported(("glibc", "2.34"), "madvise")
  assert benchlib.huge_pages_unsupported(("", ""), "madvise") == "not glibc"
  enabled = tmp_path / "enabled"
  enabled.write_text("always [madvise] never\n")
  assert benchlib.transparent_huge_pages_mode(enabled) == "madvise"
  enabled.write_text("[never]\n")
  assert benchlib.transparent_huge_pages_mode(enabled) == "never"
  assert benchlib.transparent_huge_pages_mode(tmp_path / "absent") is None


@pytest.mark.skipif(bool(benchlib.huge_pages_unsupported()),
                    reason="needs glibc 2.35+ and transparent huge pages (madvise or always)")
def test_the_tunable_in_the_environment_brings_memory_in_2_mib_pages():
  default = _probe(_FAULT_PROBE)
  tuned = _probe(_FAULT_PROBE, env={"GLIBC_TUNABLES": benchlib.HUGE_PAGES_TUNABLE})
  pages = 64 * 2**20 // 4096
  # Default: one fault per 4 KiB page. Huge pages: one per 2 MiB where the kernel has a free
  # huge page (it falls back to 4 KiB pages where it has none: a quarter is allowed).
  assert default["faults"] > pages // 2, default
  assert tuned["faults"] < pages // 4, tuned
