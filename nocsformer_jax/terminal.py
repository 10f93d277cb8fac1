"""What the main job prints: the library's INFO lines, a progress line, where the files are,
and a command-line mistake in one line.

Orbax, TFDS and clu log through `absl.logging`, JAX through Python's `logging`: every record
reaches absl's handler on the root logger, most from the 'absl' logger. `show_library_info_only`
filters that handler by the file a record comes from, so the INFO lines on the terminal are this
package's; the others' warnings and errors still show. Standard library and absl only: `main`
imports it before JAX or TensorFlow load.
"""

import logging as std_logging
import math
import os
import sys

from absl import flags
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


def exit_with(message: str) -> None:
  """Ends the program: `error: MESSAGE` on stderr, exit status 2 (a usage error)."""
  print(f"error: {message}", file=sys.stderr)
  sys.exit(2)


def parse_flags(argv: list[str], config_flag) -> list[str]:
  """absl's flag parsing (`app.run`'s `flags_parser`), a mistake in one line and exit
  status 2 instead of a traceback. `config_flag`: the `DEFINE_config_file` holder."""
  try:
    remaining = flags.FLAGS(argv)
    config_flag.value.keys()  # A config file that cannot be read raises only when accessed.
  except flags.Error as e:
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    head = lines[0].removeprefix("flag ")
    if len(lines) > 1:  # A config file's own error, with its traceback: the exception's line.
      head = head.split(": Error whilst parsing config file")[0].removesuffix(":")
      head += ": " + lines[-1].split(": ", 1)[-1]
    exit_with(head)
  except (AttributeError, KeyError) as e:  # `--config.FIELD=...` for a field that does not exist.
    missing = e
    while missing is not None and not isinstance(missing, KeyError):
      missing = missing.__context__
    if missing is None or not missing.args:
      raise
    key, _, hint = str(missing.args[0]).partition("\n")  # ml_collections: "'key'\nDid you mean".
    overrides = [arg.split("=", 1)[0] for arg in argv if arg.startswith("--config.")]
    named = [arg for arg in overrides if key.strip("'") in arg.split(".")] or ["--config"]
    exit_with(f"{named[0]}: the config has no field {key}. {hint}".strip())
  except OSError as e:
    config = next((arg for arg in argv if arg.startswith("--config=")), "--config")
    exit_with(f"{config}: {str(e).strip().splitlines()[-1].strip()}")
  return remaining
