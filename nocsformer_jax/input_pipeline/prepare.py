"""`ensure_dataset`: builds the configured TFDS dataset with the `tfds build` CLI when absent."""

import json
import pathlib
import subprocess
import sys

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


def ensure_dataset(config: ml_collections.ConfigDict) -> None:
  """Builds the TFDS dataset with the `tfds build` CLI when it is absent.

  The library reads prepared datasets by name; it never imports the builder
  (SPEC §8), so building goes through the command line, exactly as a user
  would run it. Only the synthetic config can be built without manual data.
  A version in the name (`omninocs/synthetic:1.1.0`) must be the one prepared:
  an older build in the same data_dir is then rebuilt, not silently read.
  """
  name, builder_config, version = split_dataset_name(config.data.name)
  # TFDS's own default ($TFDS_DATA_DIR, else ~/tensorflow_datasets): where tfds.builder reads.
  data_dir = config.data.data_dir or tfds.core.constants.get_default_data_dir()
  prepared = lambda: list(epath.Path(data_dir, name, builder_config).glob(
      f"{version or '*'}/dataset_info.json"))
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
  logging.info("Building %s: %s", config.data.name, " ".join(command))
  if jax.process_index() == 0:
    result = subprocess.run(command, check=False, stderr=subprocess.PIPE, text=True)
    if result.returncode != 0:
      sys.stderr.write(result.stderr)  # The build's own log, then the one line that matters.
      raise SetupError(f"building {config.data.name} failed (`{' '.join(command)}` exited "
                       f"{result.returncode}): {_last_error_line(result.stderr)}")
    if not prepared():
      raise SetupError(f"`{' '.join(command)}` did not prepare {config.data.name} in "
                       f"{data_dir} (the builder in {builder_dir} makes another version?)")
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # pylint: disable=g-import-not-at-top
    multihost_utils.sync_global_devices("dataset_built")
