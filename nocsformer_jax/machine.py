"""What machine a figure came from: CPU model, its vector ISA, library versions.

Floating-point results of the same code differ in their last bits between
CPUs (OpenBLAS, NumPy's SIMD loops and XLA:CPU pick kernels by the vector
extensions they find: AVX2/FMA on one machine, AVX-512/AMX on another), so a
number is only reproducible bit for bit with the CPU it was measured on. The
benchmarks (`bench/`) and the evaluator (`eval_<step>.json`) record this next
to their figures.
"""

import datetime
import os
import pathlib
import platform
import sys
from typing import Sequence

# The /proc/cpuinfo flags that decide which kernels the numeric libraries run.
_ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile",
              "asimd", "sve")


def _cpuinfo_field(name: str) -> str | None:
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith(name) and ":" in line:
        return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return None


def cpu_model() -> str:
  """The CPU's model string (/proc/cpuinfo), e.g. 'AMD EPYC'; else platform's guess."""
  return _cpuinfo_field("model name") or platform.processor() or "unknown"


def cpu_isa() -> list[str]:
  """The vector extensions of `_ISA_FLAGS` this CPU has (empty where unknown)."""
  flags = set((_cpuinfo_field("flags") or _cpuinfo_field("Features") or "").split())
  return [f for f in _ISA_FLAGS if f in flags]


def machine_info(extra_modules: Sequence[str] = ()) -> dict:
  """nproc, CPU model and ISA, load, date, versions of jax/jaxlib/numpy (+ `extra_modules`).

  Modules are only reported if importable; none is imported that is not
  already loaded unless asked for.
  """
  info = {"nproc": os.cpu_count(), "affinity_cpus": len(os.sched_getaffinity(0)),
          "cpu_model": cpu_model(), "cpu_isa": cpu_isa(), "loadavg_1m": os.getloadavg()[0],
          "date": datetime.datetime.now().isoformat(timespec="seconds"),
          "python": platform.python_version()}
  for name in ("jax", "jaxlib", "numpy", *extra_modules):
    module = sys.modules.get(name)
    if module is None:
      try:
        module = __import__(name)
      except ImportError:
        continue
    info[name] = getattr(module, "__version__", "?")
  # Environment settings that change the kernels chosen (see README, Tests).
  for var in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "XLA_FLAGS"):
    if os.environ.get(var):
      info[var] = os.environ[var]
  return info
