"""`python -m nocsformer_jax.tools.validate_release` exit codes and report."""

import subprocess
import sys

import numpy as np
import pytest

from nocsformer_jax.data import release


def _run(root):
  return subprocess.run([sys.executable, "-m", "nocsformer_jax.tools.validate_release", str(root)],
                        capture_output=True, text=True, timeout=120)


def _write(root, size):
  frame = release.Frame("i.png", "s/frame_0", 1.0, np.array([10., 10., 2., 2.]),
                        [release.ObjectAnnotation(1, "chair", np.eye(3), np.array([0., 0., 3.]),
                                                  np.asarray(size, float))], image_size=(4, 4))
  raw = np.zeros((4, 4, 4), np.uint16)
  inst = np.zeros((4, 4), np.uint16)
  inst[1:3, 1:3] = 1
  release.write_frame_maps(root, frame, raw, inst)
  release.write_metadata(root, "sunrgbd", "test", [frame])


@pytest.mark.slow
def test_exit_codes(tmp_path):
  _write(tmp_path / "good", [1, 1, 1])
  _write(tmp_path / "bad", [1, -1, 1])
  good, bad = _run(tmp_path / "good"), _run(tmp_path / "bad")
  assert good.returncode == 0, good.stdout + good.stderr
  assert "frames: 1" in good.stdout and "OK" in good.stdout
  assert bad.returncode == 1, bad.stdout + bad.stderr
  assert "BAD s/frame_0: object 1: size [1.0, -1.0, 1.0] must be > 0" in bad.stdout


@pytest.mark.slow
def test_images_flag_checks_the_source_images(tmp_path):
  import cv2  # pylint: disable=g-import-not-at-top
  _write(tmp_path / "release", [1, 1, 1])
  images_root = tmp_path / "images"
  run = lambda: subprocess.run(  # pylint: disable=g-long-lambda
      [sys.executable, "-m", "nocsformer_jax.tools.validate_release", str(tmp_path / "release"),
       f"--images={images_root}"], capture_output=True, text=True, timeout=120)
  missing = run()
  assert missing.returncode == 1 and "BAD s/frame_0: image" in missing.stdout, missing.stdout
  assert "i.png" in missing.stdout and "is missing" in missing.stdout
  (images_root / "sunrgbd").mkdir(parents=True)
  cv2.imwrite(str(images_root / "sunrgbd" / "i.png"), np.zeros((4, 4, 3), np.uint8))
  found = run()
  assert found.returncode == 0, found.stdout + found.stderr
  assert "source images checked: 1" in found.stdout
