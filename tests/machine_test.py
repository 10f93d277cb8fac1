"""machine: the CPU and versions recorded next to every figure."""

import json

from nocsformer_jax import machine


def test_machine_info_names_the_cpu_its_isa_and_versions(monkeypatch):
  monkeypatch.setenv("OPENBLAS_CORETYPE", "Sandybridge")
  info = machine.machine_info(("json",))
  assert info["cpu_model"] == machine.cpu_model() and info["cpu_model"]
  assert set(info["cpu_isa"]) <= set(machine._ISA_FLAGS)  # pylint: disable=protected-access
  assert info["numpy"] and info["jax"]
  # A setting that changes the kernels is part of the record.
  assert info["OPENBLAS_CORETYPE"] == "Sandybridge"
  json.dumps(info)  # Goes into eval_<step>.json and the bench JSON as it is.


def test_cpu_isa_reads_the_cpuinfo_flags(monkeypatch):
  text = "model name\t: Test CPU\nflags\t\t: fpu sse2 avx2 fma avx512f amx_tile\n"
  monkeypatch.setattr(machine.pathlib.Path, "read_text", lambda self: text)
  assert machine.cpu_model() == "Test CPU"
  assert machine.cpu_isa() == ["avx2", "fma", "avx512f", "amx_tile"]
