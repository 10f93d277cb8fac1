"""The installed package (`pip install .`, not editable) works without the checkout.

The package is installed into a folder from a copy of what `setup.py` packages (no
`datasets/`, no `tests/`), then imported from there in a directory outside the checkout,
with this environment's site-packages for the dependencies.
"""

import importlib.util
import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap

import pytest
import tensorflow_datasets as tfds

REPO = pathlib.Path(__file__).resolve().parents[1]
# A custom config of the synthetic scenes: a few tiny frames.
TINY = {"name": "synthetic_pkg", "synthetic": True, "synthetic_frames": {"train": 2, "val": 1},
        "synthetic_image_size": [32, 48]}


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> pathlib.Path:
  """A folder holding the package as `pip install --no-deps --target` installs it."""
  src = tmp_path_factory.mktemp("src")
  ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
  shutil.copy(REPO / "setup.py", src)
  for folder in ("nocsformer_jax", "configs"):
    shutil.copytree(REPO / folder, src / folder, ignore=ignore)
  site = tmp_path_factory.mktemp("site")
  # Without build isolation where setuptools is here: no package index needed.
  isolation = [] if importlib.util.find_spec("setuptools") is None else ["--no-build-isolation"]
  subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", *isolation,
                  "--target", str(site), str(src)], check=True, timeout=600)
  return site


def _run_outside(site: pathlib.Path, cwd: pathlib.Path, script: str) -> dict:
  """Runs `script` in `cwd` with only `site` added to the path; returns its JSON line."""
  env = dict(os.environ, PYTHONPATH=str(site), TF_CPP_MIN_LOG_LEVEL="3",
             CUDA_VISIBLE_DEVICES="")
  result = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600, check=False)
  assert result.returncode == 0, result.stderr[-3000:]
  return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_the_installed_package_builds_the_synthetic_dataset_outside_the_checkout(
    site, tmp_path):
  data_dir = tmp_path / "data"
  out = _run_outside(site, tmp_path, f"""
      import importlib.util, json, pathlib, subprocess, sys
      import ml_collections
      import nocsformer_jax
      from nocsformer_jax import config_checks
      from nocsformer_jax import input_pipeline
      from nocsformer_jax.configs import omninocs

      builder = importlib.util.find_spec(input_pipeline.BUILDER_MODULE).origin
      configs = subprocess.run([sys.executable, "-m", "nocsformer_jax.configs"],
                               capture_output=True, text=True, check=True).stdout.strip()
      # Absent and not to be built: the error names the command that builds it here.
      config = omninocs.get_config("tiny")
      config.data.data_dir, config.data.build_if_missing = {str(data_dir)!r}, False
      try:
        input_pipeline.ensure_dataset(config)
        how = None
      except config_checks.SetupError as e:
        how = str(e)
      # The prepare path's build, with a tiny config of the synthetic scenes.
      prepared = lambda: (pathlib.Path({str(data_dir)!r}) / "omninocs" / "synthetic_pkg").is_dir()
      command = input_pipeline.build_command("omninocs", {json.dumps(TINY)!r}, {str(data_dir)!r})
      subprocess.run(command, check=True, capture_output=True)
      assert prepared()
      print(json.dumps({{"package": nocsformer_jax.__file__, "builder": builder,
                         "configs": configs, "tiny_name": config.data.name, "how": how,
                         "command": command}}))
      """)
  for key in ("package", "builder", "configs"):
    assert pathlib.Path(out[key]).resolve().is_relative_to(site.resolve()), (key, out[key])
  assert pathlib.Path(out["configs"], "omninocs.py").is_file()
  assert out["tiny_name"].startswith("omninocs/synthetic")  # The installed config reads.
  assert "--imports=nocsformer_jax.tfds.omninocs.omninocs_dataset_builder" in out["how"]
  # Nothing of the checkout but the interpreter (a venv may live inside the checkout).
  assert not any(str(REPO) in part for part in out["command"][1:])
  version, = [p.name for p in (data_dir / "omninocs" / "synthetic_pkg").iterdir()]
  builder = tfds.builder_from_directory(str(data_dir / "omninocs" / "synthetic_pkg" / version))
  assert {k: v.num_examples for k, v in builder.info.splits.items()} == {"train": 2, "val": 1}
  assert "krishnan2024omninocs" in builder.info.citation  # Package data.
