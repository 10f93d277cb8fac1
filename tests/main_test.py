"""The main command line: a mistake ends in one line on stderr and exit status 2, before any
model is built."""

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


def _main(*args, timeout=120):
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")
  return subprocess.run([sys.executable, "-m", "nocsformer_jax.main", *args], cwd=REPO, env=env,
                        capture_output=True, text=True, timeout=timeout)


def _assert_one_line_error(result, *expected):
  assert result.returncode == 2, result.stderr[-3000:]
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-3000:]
  for text in expected:
    assert text in lines[0], lines[0]


def test_a_config_field_that_does_not_exist_says_what_was_meant(tmp_path):
  result = _main("--config=configs/omninocs.py:tiny", "--config.totl_steps=1",
                 f"--workdir={tmp_path / 'wd'}")
  _assert_one_line_error(result, "--config.totl_steps", "'totl_steps'",
                         'Did you mean "total_steps" instead of "totl_steps"?')
  nested = _main("--config=configs/omninocs.py:tiny", "--config.model.nocs_head.widht=8",
                 f"--workdir={tmp_path / 'wd'}")
  _assert_one_line_error(nested, "--config.model.nocs_head.widht", 'Did you mean "width"')
  assert not (tmp_path / "wd").exists()


def test_an_unknown_variant_names_the_known_ones(tmp_path):
  result = _main("--config=configs/omninocs.py:synthetc", f"--workdir={tmp_path}")
  _assert_one_line_error(result, "--config=configs/omninocs.py:synthetc",
                         "unknown config variant 'synthetc'", "synthetic", "tiny")


def test_other_flag_mistakes_are_one_line_too(tmp_path):
  _assert_one_line_error(_main("--config=configs/missing.py", f"--workdir={tmp_path}"),
                         "--config=configs/missing.py", "No such file")
  _assert_one_line_error(_main("--config=configs/omninocs.py:tiny"), "--workdir")
  _assert_one_line_error(_main("--config=configs/omninocs.py:tiny", f"--workdir={tmp_path}",
                               "--config.total_steps=many"), "--config.total_steps=many")
  _assert_one_line_error(_main("--config=configs/omninocs.py:tiny", f"--workdir={tmp_path}",
                               "--mdoe=eval"), "mdoe")


@pytest.mark.slow
def test_evaluating_a_step_that_was_never_saved_names_the_saved_ones(tmp_path):
  from nocsformer_jax import checkpointing  # pylint: disable=g-import-not-at-top
  ckpt = checkpointing.Checkpointer(tmp_path, async_save=False)
  for step in (2, 4):
    ckpt.save(step, {"w": np.zeros(3, np.float32)}, {"examples": 2 * step}, force=True)
  ckpt.close()
  result = _main("--config=configs/omninocs.py:tiny", f"--workdir={tmp_path}", "--mode=eval",
                 "--eval_step=3", timeout=300)
  _assert_one_line_error(result, "--eval_step=3", "saved steps: 2, 4")
  empty = _main("--config=configs/omninocs.py:tiny", f"--workdir={tmp_path / 'new'}",
                "--mode=eval", "--eval_step=3", timeout=300)
  _assert_one_line_error(empty, "--eval_step=3", "saved steps: none")
