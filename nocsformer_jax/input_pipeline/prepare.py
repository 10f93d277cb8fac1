"""`ensure_dataset`: builds the configured TFDS dataset with the `tfds build` CLI when absent."""

import json
import os
import pathlib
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

from nocsformer_jax.config_checks import SetupError


def default_builder_dir() -> pathlib.Path:
  """`datasets/omninocs` of this checkout (the TFDS builder lives outside the package)."""
  return pathlib.Path(__file__).resolve().parents[2] / "datasets" / "omninocs"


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


def _last_error_line(stderr: str) -> str:
  """The exception line of a Python traceback in `stderr` (else its last line)."""
  lines = [line.strip() for line in stderr.splitlines() if line.strip()]
  errors = [line for line in lines if ": " in line and line.split(":", 1)[0].endswith(
      ("Error", "Exception", "BadFrame"))]
  return (errors or lines or ["(no output)"])[-1]


def _run_build(name: str, command: list[str], prepared: Callable[[], bool], data_dir: str,
               builder_dir: str) -> None:
  """Runs the `tfds build` `command` (on process 0) and waits; one log line, not its output.

  Its output goes to a log file (not a pipe, which its progress bars would fill unread):
  deleted after a good build, named in the `SetupError` of a failed one.
  """
  if jax.process_index() == 0:
    logging.info("Building %s in %s", name, data_dir)
    start = time.time()
    with tempfile.NamedTemporaryFile("w+", prefix="tfds_build_", suffix=".log",
                                     delete=False) as log:
      returncode = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT).returncode
      log.seek(0)
      output = log.read()
    if returncode != 0:
      raise SetupError(f"building {name} failed (`{' '.join(command)}` exited {returncode}): "
                       f"{_last_error_line(output)}; its log: {log.name}")
    os.remove(log.name)
    if not prepared():
      raise SetupError(f"`{' '.join(command)}` did not prepare {name} in {data_dir} (the "
                       f"builder in {builder_dir} makes another version?)")
    logging.info("Built %s in %.0f s at %s", name, time.time() - start, data_dir)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
    multihost_utils.sync_global_devices("dataset_built")


def ensure_dataset(config: ml_collections.ConfigDict) -> None:
  """Builds the TFDS dataset with the `tfds build` CLI when it is absent.

  The library reads prepared datasets by name; it never imports the builder
  (SPEC §8), so building goes through the command line, exactly as a user
  would run it. Only the synthetic config can be built without manual data.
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
  how = (f"`tfds build datasets/omninocs --config={builder_config} --data_dir={data_dir}"
         + ("" if _builds_without_manual_data(builder_config) else " --manual_dir=MANUAL") + "`")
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
  builder_dir = config.data.builder_dir or str(default_builder_dir())
  command = [sys.executable, "-m", "tensorflow_datasets.scripts.cli.main", "build", builder_dir,
             f"--data_dir={data_dir}"]
  if builder_config:
    command.append(f"--config={builder_config}")
  if config.data.manual_dir:
    command.append(f"--manual_dir={config.data.manual_dir}")
  _run_build(config.data.name, command, prepared, data_dir, builder_dir)
