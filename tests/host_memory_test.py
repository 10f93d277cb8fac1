"""host_memory: with the settings applied, a repeated jitted call reuses its output pages."""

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
