"""nocsformer_jax.cli: absl flags, and a mistake at the command line in one line with status 2."""

import pathlib
import subprocess
import sys
import types

from absl import app
from absl import flags
import command_lines  # tests/helpers (conftest.py puts it on the path)
import pytest

from nocsformer_jax import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]


class _Tool:
  """A command line as the library writes them: `define_flags`, `main(argv, defined)`."""

  calls = []

  @staticmethod
  def define_flags(flag_values=flags.FLAGS):
    defined = types.SimpleNamespace(
        out=flags.DEFINE_string("out", None, "Output.", flag_values=flag_values),
        count=flags.DEFINE_integer("count", 1, "How many.", lower_bound=1,
                                   flag_values=flag_values),
        mode=flags.DEFINE_enum("mode", "a", ["a", "b"], "Mode.", flag_values=flag_values))
    flags.mark_flag_as_required("out", flag_values=flag_values)
    return defined

  @staticmethod
  def main(argv, defined):
    if defined.mode.value == "b" and len(argv) > 1:
      raise app.UsageError(f"--mode=b takes no arguments, got {argv[1:]}\n(two lines)")
    _Tool.calls.append((argv[1:], vars(cli.values(defined))))
    return None


@pytest.mark.parametrize("args, message", [
    (["--count=x"], "error: flag --count=x: invalid literal for int() with base 10: 'x'"),
    (["--count=0"], "error: flag --count=0: 0 is not a positive integer"),
    (["--mode=c"], "error: flag --mode=c: value should be one of <a|b>"),
    (["--outt=d"], "error: Unknown command line flag 'outt'. Did you mean: out ?"),
    ([], "error: flag --out=None: Flag --out must have a value other than None."),
    (["--mode=b", "x"], "error: --mode=b takes no arguments, got ['x'] (two lines)"),
])
def test_a_mistake_is_one_line_and_status_2(args, message, capsys):
  _Tool.calls.clear()
  out = [] if not args else ["--out=d"]
  assert command_lines.run(_Tool, *out, *args) == cli.USAGE_ERROR_STATUS == 2
  captured = capsys.readouterr()
  assert captured.err == message + "\n" and not captured.out
  assert not _Tool.calls  # main did not run, or stopped at the mistake.


def test_values_and_leftover_arguments_reach_main():
  _Tool.calls.clear()
  assert command_lines.run(_Tool, "first", "--out=d", "--count", "3", "second") == 0
  assert _Tool.calls == [(["first", "second"], {"out": "d", "count": 3, "mode": "a"})]


def test_no_arguments_names_the_ones_left():
  cli.no_arguments(["prog"])
  with pytest.raises(app.UsageError, match=r"unexpected arguments \['x', 'y'\]"):
    cli.no_arguments(["prog", "x", "y"])


# Every command line of the package, with one of its flags; all but convert_dinov2 (whose
# converter is JAX code) answer --help without loading JAX or TensorFlow.
PROGRAMS = {
    "nocsformer_jax.main": "--workdir",
    "nocsformer_jax.predict": "--checkpoint",
    "nocsformer_jax.benchmark": "--ground_truth",
    "nocsformer_jax.tools.make_synthetic": "--image_size",
    "nocsformer_jax.tools.plot_run": "--smooth",
    "nocsformer_jax.tools.validate_release": "--max_problems",
    "nocsformer_jax.tools.prepare_nocs": "--manifest",
    "nocsformer_jax.tools.import_kitti": "--nocs_normalization",
    "nocsformer_jax.tools.nocs_ray_error": "--data_dir",
    "nocsformer_jax.tools.loss_shares": "--batches",
    "nocsformer_jax.tools.convert_dinov2": "--num_heads",
}

_HELP = """
import runpy, sys
sys.argv = [sys.argv[1], "--help"]
try:
  runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
except SystemExit:
  pass
print("loaded:", sorted(m for m in ("jax", "tensorflow") if m in sys.modules))
"""


@pytest.mark.slow
@pytest.mark.parametrize("program", sorted(PROGRAMS))
def test_help_lists_the_flags(program):
  proc = subprocess.run([sys.executable, "-c", _HELP, program], capture_output=True, text=True,
                        cwd=ROOT, timeout=120)
  assert f"  {PROGRAMS[program]}:" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-2000:]
  loaded = proc.stdout.strip().splitlines()[-1]
  if program == "nocsformer_jax.tools.convert_dinov2":
    assert loaded == "loaded: ['jax']", loaded
  else:
    assert loaded == "loaded: []", loaded


@pytest.mark.slow
def test_a_program_reports_a_bad_flag_in_one_line():
  proc = subprocess.run([sys.executable, "-m", "nocsformer_jax.tools.validate_release",
                         "--max_problems=many", "root"], capture_output=True, text=True,
                        cwd=ROOT, timeout=120)
  assert proc.returncode == 2, proc.stderr
  assert proc.stderr == ("error: flag --max_problems=many: invalid literal for int() with "
                         "base 10: 'many'\n")
