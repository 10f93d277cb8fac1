"""What the main job prints: the library's INFO lines, a progress line, where the files are.

Orbax, TFDS and clu log through `absl.logging`, JAX through Python's `logging`: every record
reaches absl's handler on the root logger, most from the 'absl' logger. `show_library_info_only`
filters that handler by the file a record comes from, so the INFO lines on the terminal are this
package's; the others' warnings and errors still show. Standard library and absl only: `main`
imports it before JAX or TensorFlow load.
"""

import logging as std_logging
import math
import os

from absl import logging

PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__)) + os.sep


class LibraryInfoOnly(std_logging.Filter):
  """Passes WARNING and above from anywhere, lower levels only from this package's files."""

  def filter(self, record: std_logging.LogRecord) -> bool:
    return (record.levelno >= std_logging.WARNING
            or os.path.abspath(record.pathname).startswith(PACKAGE_DIR))


def show_library_info_only() -> LibraryInfoOnly:
  """Installs `LibraryInfoOnly` on absl's handler (once); returns it."""
  handler = logging.get_absl_handler()
  for existing in handler.filters:
    if isinstance(existing, LibraryInfoOnly):
      return existing
  library_only = LibraryInfoOnly()
  handler.addFilter(library_only)
  return library_only


def format_duration(seconds: float) -> str:
  """`3h05m`, `4m07s`, `12s`; `?` for an unknown (infinite or NaN) duration."""
  if not math.isfinite(seconds):
    return "?"
  seconds = max(int(round(seconds)), 0)
  hours, rest = divmod(seconds, 3600)
  minutes, secs = divmod(rest, 60)
  if hours:
    return f"{hours}h{minutes:02d}m"
  if minutes:
    return f"{minutes}m{secs:02d}s"
  return f"{secs}s"


def progress_line(step: int, total_steps: int, loss: float, steps_per_sec: float,
                  eta_seconds: float | None) -> str:
  """`step 20/1000  loss 1.2345  2.50 steps/s  ETA 6m32s` (`ETA ?` for None)."""
  eta = format_duration(math.inf if eta_seconds is None else eta_seconds)
  return f"step {step}/{total_steps}  loss {loss:.4f}  {steps_per_sec:.2f} steps/s  ETA {eta}"


def files_summary(workdir, step: int) -> str:
  """Where a run's files are: those of `workdir` (an `epath.Path`) that exist, one a line."""
  entries = [
      ("config.json", "the config the run trained with (the predictor rebuilds the model "
                      "from it)"),
      ("metrics.jsonl", "train metrics, one JSON object per logged step"),
      ("checkpoints", "the saved steps (`python -m nocsformer_jax.predict --checkpoint=DIR`)"),
      (f"eval_{step}.json", f"eval metrics of step {step}, beside the baselines'"),
      (f"eval_{step}_vis", "figures of eval frames: predicted beside ground truth"),
      (f"predictions_{step}", "release-format predictions of the eval split"),
  ]
  lines = [f"Files of this run in {workdir}:"]
  width = max(len(name) + 1 for name, _ in entries)
  for name, what in entries:
    path = workdir / name
    if path.exists():
      shown = name + ("/" if path.is_dir() else "")
      lines.append(f"  {shown:<{width}}  {what}")
  lines.append(f"  TensorBoard: tensorboard --logdir={workdir}")
  return "\n".join(lines)
