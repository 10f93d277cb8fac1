"""Entry point: `python -m nocsformer_jax.main --config=configs/omninocs.py[:ARG] --workdir=DIR`.

Thin on purpose (flax examples style): parse flags, hand the config to `run`, which
checks it and dispatches on `--mode` to `train.train`, the eval loop, or
`train_and_evaluate` (both in turn). Everything else is in the config. Exit status 2,
with one line on stderr, for config values no run can use (`config_checks.check_config`)
and for a run that cannot start here (`config_checks.SetupError`: a workdir that is a
file, a dataset that is not prepared and cannot be built, conventions that contradict
the dataset's).

The library is imported inside the functions, not at the top: `--help` then answers
without loading JAX and TensorFlow (~6 s), and the host malloc settings are made before
anything else allocates (host_memory.py). On CPU hosts the program first runs itself
again with malloc on transparent huge pages (`--huge_pages`, same PID and arguments).
This module is the top of the import graph, so the late imports hide no cycle.
"""

import functools
import sys
import types
from typing import Any

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

from nocsformer_jax import host_memory  # Standard library only: --help stays fast.

def train_and_evaluate(config, workdir: str) -> dict[str, Any]:
  """Trains, then evaluates the final checkpoint; returns `{"train": ..., "eval": ...}`."""
  from nocsformer_jax import eval_loop  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import train  # pylint: disable=g-import-not-at-top
  train_metrics = train.train(config, workdir)
  eval_metrics = eval_loop.evaluate_checkpoint(config, workdir, step=config.total_steps)
  return {"train": train_metrics, "eval": eval_metrics}


def run(config, workdir: str, mode: str = "train_and_eval",
        eval_step: int | None = None) -> dict[str, Any]:
  """Config check, multi-host init, then train / eval / both (`--mode`)."""
  # pylint: disable=g-import-not-at-top
  from nocsformer_jax import checkpointing
  from nocsformer_jax import config_checks
  from nocsformer_jax import eval_loop
  from nocsformer_jax import sharding
  from nocsformer_jax import train
  # pylint: enable=g-import-not-at-top
  config_checks.check_config(config)
  path = checkpointing.workdir_path(workdir)
  if path.exists() and not path.is_dir():
    raise config_checks.SetupError(f"--workdir={workdir} exists and is not a directory; give "
                                   "a new or an existing run's folder")
  sharding.initialize_multihost(config)
  if mode == "train":
    return train.train(config, workdir)
  if mode == "eval":
    if eval_step is not None:
      return eval_loop.evaluate_checkpoint(config, workdir, step=eval_step)
    return eval_loop.continuous_eval(config, workdir)
  if mode == "train_and_eval":
    return train_and_evaluate(config, workdir)
  raise ValueError(f"unknown mode {mode!r}; expected train, eval or train_and_eval")


def define_flags() -> types.SimpleNamespace:
  """The command line's flags (defined when the module runs as a program, so that importing
  `run` from here, as the tests do, defines none that could clash with a tool's)."""
  defined = types.SimpleNamespace(
      config=config_flags.DEFINE_config_file(
          "config", None, "Experiment config file, e.g. configs/omninocs.py:synthetic.",
          lock_config=True),
      workdir=flags.DEFINE_string("workdir", None,
                                  "Directory for checkpoints, metrics and outputs."),
      mode=flags.DEFINE_enum("mode", "train_and_eval", ["train", "eval", "train_and_eval"],
                             "train: train only; eval: evaluate checkpoints as they appear; "
                             "train_and_eval: train, then evaluate the final model."),
      eval_step=flags.DEFINE_integer("eval_step", None,
                                     "With --mode=eval: evaluate only this checkpoint step."),
      host_malloc=flags.DEFINE_enum(
          "host_malloc", "off", list(host_memory.MODES),
          "glibc malloc settings that let XLA:CPU reuse its large buffers (host_memory.py): "
          "1.5x on the ViT-B forward at 896 px on CPU, no measurable change on the synthetic "
          "train step. auto = on unless an accelerator backend is installed."),
      huge_pages=flags.DEFINE_enum(
          "huge_pages", "auto", list(host_memory.MODES),
          "Run again with glibc's malloc on transparent huge pages (host_memory.py; glibc "
          "2.35+, THP madvise or always): the synthetic main job in 0.83-0.96x the time on "
          "CPU. auto = on unless an accelerator backend is installed."))
  flags.mark_flags_as_required(["config", "workdir"])
  return defined


def main(argv, defined: types.SimpleNamespace):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
  # First: it starts the program again when it applies. Then, before anything starts JAX,
  # the malloc settings (host_memory.py says why).
  huge_pages = host_memory.exec_with_huge_pages(defined.huge_pages.value)
  logging.info("huge pages: %s; host malloc settings: %s", huge_pages,
               host_memory.maybe_reuse_freed_memory(defined.host_malloc.value))
  from nocsformer_jax import config_checks  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.data import conventions  # pylint: disable=g-import-not-at-top
  try:
    run(defined.config.value, defined.workdir.value, mode=defined.mode.value,
        eval_step=defined.eval_step.value)
  except (config_checks.ConfigError, conventions.ConventionError) as e:
    # Config values, workdir, dataset: one line that says what to do, not a traceback.
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  logging.set_verbosity(logging.INFO)
  app.run(functools.partial(main, defined=define_flags()))
