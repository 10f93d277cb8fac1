"""`python -m nocsformer_jax.tools.make_synthetic` end to end (tiny)."""

import command_lines  # tests/helpers (conftest.py puts it on the path)
import cv2
import numpy as np

from nocsformer_jax.data import release
from nocsformer_jax.data import synthetic
from nocsformer_jax.data import validation
from nocsformer_jax.tools import make_synthetic


def test_split_counts():
  assert make_synthetic.split_counts(100) == {"train": 80, "val": 10, "test": 10}
  assert make_synthetic.split_counts(3) == {"train": 1, "val": 1, "test": 1}
  assert make_synthetic.split_counts(2) == {"train": 2, "val": 0, "test": 0}


def test_writes_valid_release_with_images_and_depth(tmp_path):
  assert command_lines.run(make_synthetic, "--out", tmp_path, "--num_frames", "3",
                           "--image_size", "32x40", "--seed", "1") == 0
  root = tmp_path / synthetic.RELEASE_DIR
  report = validation.validate_release(root)
  assert report.ok, report.format()
  assert [s for _, s, _ in release.metadata_files(root)] == ["test", "train", "val"]
  frame = next(release.read_frames(root, split="val"))
  image = cv2.imread(str(synthetic.images_root(tmp_path) / frame.image_name))
  depth = cv2.imread(str(synthetic.depth_root(tmp_path) / frame.image_name), cv2.IMREAD_UNCHANGED)
  assert image.shape == (32, 40, 3) and depth.shape == (32, 40) and depth.dtype == np.uint16
  expected = synthetic.render_frame(synthetic.frame_rng(1, "val", 0), (32, 40))
  np.testing.assert_array_equal(image[..., ::-1], expected["image"])
  mm = np.round(expected["depth"] / synthetic.DEPTH_UNITS)
  np.testing.assert_array_equal(depth, np.where(mm < 65535, mm, 0))  # Beyond 65.5 m: no depth.


def test_lidar_splits_write_the_renderers_sparse_frames(tmp_path):
  args = ["--out", str(tmp_path), "--num_train", "1", "--num_val", "1", "--num_test", "0",
          "--image_size", "48", "--seed", "2", "--lidar_splits", "train",
          "--lidar_line_spacing", "6", "--lidar_point_spacing", "2", "--lidar_dropout", "0"]
  assert command_lines.run(make_synthetic, *args) == 0
  root = tmp_path / synthetic.RELEASE_DIR
  pattern = synthetic.LidarPattern(6.0, 2.0, 0.0)
  for split, lidar in (("train", pattern), ("val", None)):
    frame = next(release.read_frames(root, split=split))
    expected = synthetic.render_frame(synthetic.frame_rng(2, split, 0), (48, 48), lidar=lidar)
    np.testing.assert_array_equal(release.read_nocs_raw(root, frame), expected["nocs_raw"])


def test_symmetric_labels_flag_reaches_the_renderer(tmp_path):
  for labels in ("arbitrary", "as_rendered"):
    out = tmp_path / labels
    assert command_lines.run(make_synthetic, "--out", out, "--num_train", "4", "--num_val", "0",
                             "--num_test", "0", "--image_size", "48", "--seed", "3",
                             "--symmetric_labels", labels) == 0
    root = out / synthetic.RELEASE_DIR
    for index, frame in enumerate(release.read_frames(root, split="train")):
      expected = synthetic.render_frame(synthetic.frame_rng(3, "train", index), (48, 48),
                                        symmetric_labels=labels)
      np.testing.assert_allclose([o.rotation for o in frame.objects],
                                 [o.rotation for o in expected["objects"]], atol=1e-6)
      np.testing.assert_array_equal(release.read_nocs_raw(root, frame), expected["nocs_raw"])


def test_command_line_mistakes_are_one_line_errors(tmp_path, capsys):
  cases = ((["--image_size", "4"], "image size '4' must be N or HxW with sides >= 8"),
           (["--image_size", "4x"], "image size '4x' is not N or HxW"),
           (["--lidar_dropout", "1"], "--lidar_dropout in [0, 1)"),
           (["--min_objects", "4", "--max_objects", "3"], "max_objects >= min_objects"),
           ([], "Flag --out must have a value other than None"))
  for args, message in cases:
    out = [] if not args else ["--out", tmp_path / "out"]
    assert command_lines.run(make_synthetic, *out, *args) == 2, args
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
  assert not (tmp_path / "out").exists()
