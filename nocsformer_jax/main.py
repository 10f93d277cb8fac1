"""Entry point: `python -m nocsformer_jax.main --config=configs/omninocs.py[:ARG] --workdir=DIR`.

Thin on purpose (flax examples style): parse flags, log where we run, hand
the config to `train.run` (which dispatches on `--mode`). Everything else is in the
config. Exit status 2, with one line on stderr, for config values no run can use
(`train.check_config`) and for a run that cannot start here (`train.SetupError`:
a workdir that is a file, a dataset that is not prepared and cannot be built,
conventions that contradict the dataset's).
"""

import sys

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

from nocsformer_jax import host_memory  # Standard library only: --help stays fast.

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Experiment config file, e.g. configs/omninocs.py:synthetic.",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints, metrics and outputs.")
_MODE = flags.DEFINE_enum("mode", "train_and_eval", ["train", "eval", "train_and_eval"],
                          "train: train only; eval: evaluate checkpoints as they appear; "
                          "train_and_eval: train, then evaluate the final model.")
_EVAL_STEP = flags.DEFINE_integer("eval_step", None,
                                  "With --mode=eval: evaluate only this checkpoint step.")
_HOST_MALLOC = flags.DEFINE_enum(
    "host_malloc", "off", list(host_memory.MODES),
    "glibc malloc settings that let XLA:CPU reuse its large buffers (host_memory.py): 1.5x on "
    "the ViT-B forward at 896 px on CPU, no measurable change on the synthetic train step. "
    "auto = on unless an accelerator backend is installed.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
  # Before anything starts JAX (host_memory.py says why).
  logging.info("host malloc settings: %s",
               host_memory.maybe_reuse_freed_memory(_HOST_MALLOC.value))
  # Imported here so `--help` answers without initialising JAX.
  from nocsformer_jax import train  # pylint: disable=g-import-not-at-top
  from nocsformer_jax.data import conventions  # pylint: disable=g-import-not-at-top
  try:
    train.run(_CONFIG.value, _WORKDIR.value, mode=_MODE.value, eval_step=_EVAL_STEP.value)
  except (train.ConfigError, conventions.ConventionError) as e:
    # Config values, workdir, dataset: one line that says what to do, not a traceback.
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  logging.set_verbosity(logging.INFO)
  app.run(main)
