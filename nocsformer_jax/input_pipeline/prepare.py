"""`ensure_dataset`: builds the configured TFDS dataset with the `tfds build` CLI when absent."""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from typing import Callable

from absl import logging
import jax
import ml_collections
import tensorflow_datasets as tfds
from etils import epath

from nocsformer_jax import preemption
from nocsformer_jax import sharding
from nocsformer_jax.config_checks import SetupError


# The OmniNOCS builder, installed with the package; the build command imports it, the
# library never does (SPEC §8).
BUILDER_MODULE = "nocsformer_jax.tfds.omninocs.omninocs_dataset_builder"


def split_dataset_name(full_name: str) -> tuple[str, str, str]:
  """TFDS `name[/config][:version]` -> `(name, config, version)` ('' where absent)."""
  name_and_config, _, version = full_name.partition(":")
  name, _, builder_config = name_and_config.partition("/")
  return name, builder_config, version


def _builds_without_manual_data(builder_config: str) -> bool:
  """Whether the named builder config generates its data (synthetic) rather than reading
  a manual download; custom JSON configs say so with `"synthetic": true`."""
  if builder_config.lstrip().startswith("{"):
    try:
      return bool(json.loads(builder_config).get("synthetic"))
    except (json.JSONDecodeError, AttributeError):
      return False
  return builder_config.startswith("synthetic")


def build_command(name: str, builder_config: str, data_dir: str,
                  manual_dir: str | None = None) -> list[str]:
  """The `tfds build` command line, run by this interpreter, that prepares
  `name/builder_config` in `data_dir` with the builders installed with this package
  (`BUILDER_MODULE`): the same from any directory, with or without a checkout."""
  command = [sys.executable, "-m", "tensorflow_datasets.scripts.cli.main", "build", name,
             f"--imports={BUILDER_MODULE}", f"--data_dir={data_dir}"]
  if builder_config:
    command.append(f"--config={builder_config}")
  if manual_dir:
    command.append(f"--manual_dir={manual_dir}")
  return command


def _last_error_line(stderr: str) -> str:
  """The exception line of a Python traceback in `stderr` (else its last line)."""
  lines = [line.strip() for line in stderr.splitlines() if line.strip()]
  errors = [line for line in lines if ": " in line and line.split(":", 1)[0].endswith(
      ("Error", "Exception", "BadFrame"))]
  return (errors or lines or ["(no output)"])[-1]


# How often a build's wait asks whether the run should stop: well within a scheduler's grace.
_STOP_POLL_SECS = 1.0
# How long a build may take to end after its SIGINT: within the grace, with room to exit.
_BUILD_EXIT_SECS = 10.0
# How long the other processes wait for process 0's build: a day (build longer ones first,
# with `tfds build`).
_BUILD_BARRIER_TIMEOUT_S = 24 * 3600


def _run_build(name: str, command: list[str], prepared: Callable[[], bool],
               data_dir: str, stop: Callable[[], bool] = lambda: False) -> None:
  """Runs the `tfds build` `command` (on process 0) and waits; one log line, not its output.

  Its output goes to a log file (not a pipe, which its progress bars would fill unread):
  deleted after a good build, named in the `SetupError` of a failed one. When `stop()` (a
  preemption notice) turns True the build is ended (SIGINT) and
  `preemption.Preempted` raised: TFDS writes a version into a temporary folder that it
  renames only when the build is done, and cannot take up a half-written one, so the rerun
  builds it anew.
  """
  if jax.process_index() == 0:
    logging.info("Building %s in %s", name, data_dir)
    start = time.time()
    with tempfile.NamedTemporaryFile("w+", prefix="tfds_build_", suffix=".log",
                                     delete=False) as log:
      build = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
      try:
        while (returncode := _wait(build, _STOP_POLL_SECS)) is None and not stop():
          pass
        if returncode is None:
          # SIGINT: TFDS then deletes its temporary folder on the way out (SIGTERM would
          # leave it behind).
          build.send_signal(signal.SIGINT)
          returncode = _wait(build, _BUILD_EXIT_SECS)
      finally:
        if build.poll() is None:  # Past its time, or an error of this process.
          build.kill()
          build.wait()
      log.seek(0)
      output = log.read()
    # The scheduler's SIGTERM may have reached the build (its process group) first.
    if returncode != 0 and stop():
      os.remove(log.name)
      raise preemption.Preempted(f"preempted while building {name}, nothing of it kept; "
                                 "rerun the same command to build it anew")
    if returncode != 0:
      raise SetupError(f"building {name} failed (`{' '.join(command)}` exited {returncode}): "
                       f"{_last_error_line(output)}; its log: {log.name}")
    os.remove(log.name)
    if not prepared():
      raise SetupError(f"`{' '.join(command)}` did not prepare {name} in {data_dir} (the "
                       f"builder {BUILDER_MODULE} makes another version?)")
    logging.info("Built %s in %.0f s at %s", name, time.time() - start, data_dir)
  # The others wait for process 0's build at a coordination-service barrier (a device
  # collective would give up on a build longer than its timeout).
  sharding.wait_for_processes("dataset_built", timeout_s=_BUILD_BARRIER_TIMEOUT_S)


def _wait(process: subprocess.Popen, seconds: float) -> int | None:
  """`process`'s exit status, or None if it still runs after `seconds`."""
  try:
    return process.wait(timeout=seconds)
  except subprocess.TimeoutExpired:
    return None


def ensure_dataset(config: ml_collections.ConfigDict,
                   stop: Callable[[], bool] = lambda: False) -> None:
  """Builds the TFDS dataset with the `tfds build` CLI when it is absent.

  The library reads prepared datasets by name; it never imports the builder
  (SPEC §8), so building goes through the command line (`build_command`: the
  builder installed with the package), exactly as a user would run it. Only
  the synthetic configs can be built without manual data. `stop` (a preemption notice)
  ends a build in progress (`_run_build`).
  A version in the name (`omninocs/synthetic:1.1.0`) must be the one prepared:
  an older build in the same data_dir is then rebuilt, not silently read.

  The build runs on process 0 of a multi-host run, the others wait for it. What
  makes it impossible (no manual data where it needs some, `data.build_if_missing`
  off) raises `SetupError` before anything starts.
  """
  name, builder_config, version = split_dataset_name(config.data.name)
  # TFDS's own default ($TFDS_DATA_DIR, else ~/tensorflow_datasets): where tfds.builder reads.
  data_dir = config.data.data_dir or tfds.core.constants.get_default_data_dir()
  prepared = lambda: bool(list(epath.Path(data_dir, name, builder_config).glob(
      f"{version or '*'}/dataset_info.json")))
  if prepared():
    return
  manual_placeholder = None if _builds_without_manual_data(builder_config) else "MANUAL"
  how = "`" + " ".join(["tfds", *build_command(name, builder_config, data_dir,
                                               manual_placeholder)[3:]]) + "`"
  if not config.data.build_if_missing:
    raise SetupError(f"dataset {config.data.name} is not prepared in {data_dir}; run {how}")
  if not _builds_without_manual_data(builder_config):
    manual = config.data.manual_dir
    if not manual:
      raise SetupError(
          f"dataset {config.data.name} is not prepared in {data_dir} and needs the OmniNOCS "
          "release: pass --config.data.manual_dir=MANUAL (MANUAL/omninocs/ holds the "
          "annotations, MANUAL/images/<subset>/ the source images; datasets/omninocs/README.md), "
          f"or build it first with {how}; --config=configs/omninocs.py:synthetic needs no data")
    if not epath.Path(manual, "omninocs").is_dir():
      raise SetupError(f"--config.data.manual_dir={manual}: {manual}/omninocs/ does not exist "
                       "(it must hold the release's *_metadata.json files and maps; "
                       "datasets/omninocs/README.md)")
  command = build_command(name, builder_config, data_dir, config.data.manual_dir)
  _run_build(config.data.name, command, prepared, data_dir, stop)
