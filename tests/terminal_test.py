"""terminal: INFO lines from the library only, the progress line, where a run's files are."""

import logging as std_logging
import os
import pathlib
import subprocess
import sys

from etils import epath

from nocsformer_jax import terminal

REPO = pathlib.Path(__file__).resolve().parents[1]


def _record(level, pathname):
  return std_logging.LogRecord("absl", level, pathname, 1, "message", (), None)


def test_info_passes_from_library_files_only():
  library_only = terminal.LibraryInfoOnly()
  inside = str(REPO / "nocsformer_jax" / "train.py")
  outside = "/site-packages/orbax/checkpoint/checkpoint_manager.py"
  assert library_only.filter(_record(std_logging.INFO, inside))
  assert not library_only.filter(_record(std_logging.INFO, outside))
  assert not library_only.filter(_record(std_logging.DEBUG, outside))
  for level in (std_logging.WARNING, std_logging.ERROR):
    assert library_only.filter(_record(level, outside))
  # A module whose name only starts like the package's is not the package.
  assert not library_only.filter(_record(std_logging.INFO, str(REPO / "nocsformer_jax_x.py")))


# absl.logging (as Orbax, TFDS and clu call it) and Python logging (as JAX does), through absl's
# handler: the caller's file decides. Code compiled under the library's file name logs as it.
_PROBE = """
import logging as std_logging
from absl import logging
from nocsformer_jax import terminal
logging.use_absl_handler()
logging.set_verbosity(logging.INFO)
terminal.show_library_info_only()
terminal.show_library_info_only()  # Installed once.
logging.info("orbax-like info")
std_logging.getLogger("jax._src.xla_bridge").info("jax-like info")
logging.warning("orbax-like warning")
exec(compile("logging.info('library info')", terminal.__file__, "exec"))
print(len(logging.get_absl_handler().filters))
"""


def test_the_handler_shows_the_librarys_info_and_everyones_warnings():
  result = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                          timeout=60, cwd=REPO, env=dict(os.environ))
  assert result.returncode == 0, result.stderr
  assert "library info" in result.stderr and "orbax-like warning" in result.stderr
  assert "orbax-like info" not in result.stderr and "jax-like info" not in result.stderr
  assert result.stdout.strip() == "1"


def test_durations_and_the_progress_line():
  assert terminal.format_duration(0) == "0s"
  assert terminal.format_duration(59.4) == "59s"
  assert terminal.format_duration(247) == "4m07s"
  assert terminal.format_duration(3 * 3600 + 5 * 60 + 59) == "3h05m"
  assert terminal.format_duration(float("inf")) == "?"
  assert terminal.progress_line(20, 1000, 1.23456, 2.5, 392.0) == (
      "step 20/1000  loss 1.2346  2.50 steps/s  ETA 6m32s")
  assert terminal.progress_line(10, 1000, 0.5, 0.1, None).endswith("0.10 steps/s  ETA ?")


def test_the_files_summary_names_what_exists(tmp_path):
  workdir = epath.Path(tmp_path)
  (workdir / "checkpoints" / "4").mkdir(parents=True)
  (workdir / "eval_4.json").write_text("{}")
  (workdir / "metrics.jsonl").write_text("")
  summary = terminal.files_summary(workdir, 4).splitlines()
  assert summary[0] == f"Files of this run in {tmp_path}:"
  named = [line.split()[0] for line in summary[1:-1]]
  assert named == ["metrics.jsonl", "checkpoints/", "eval_4.json"]
  assert summary[-1] == f"  TensorBoard: tensorboard --logdir={tmp_path}"
