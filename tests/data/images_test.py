"""Source image decoding: every pixel type either becomes 8-bit RGB or is refused by name."""

import cv2
import numpy as np
import pytest

from nocsformer_jax.data import images
from nocsformer_jax.data import release


def test_images_of_other_depths_become_8_bit_rgb(tmp_path):
  # 16-bit grey 0, 100 * 257, 65535 -> 0, 100, 255 (x 255 / 65535), not clipped at 255.
  cv2.imwrite(str(tmp_path / "grey16.png"), np.array([[0, 25700, 65535]], np.uint16))
  colour = np.zeros((1, 3, 3), np.uint16)
  colour[0, :, 2] = [0, 25700, 65535]  # cv2 writes BGR: the red channel.
  cv2.imwrite(str(tmp_path / "rgb16.png"), colour)
  grey, hw = images.read_image(tmp_path / "grey16.png", "f")
  assert hw == (1, 3) and grey.dtype == np.uint8
  np.testing.assert_array_equal(grey[0], [[0, 0, 0], [100, 100, 100], [255, 255, 255]])
  rgb, _ = images.read_image(tmp_path / "rgb16.png", "f")
  np.testing.assert_array_equal(rgb[0], [[0, 0, 0], [100, 0, 0], [255, 0, 0]])
  # 8-bit grey and JPEG are converted; 8-bit RGB PNGs are passed through (no array).
  cv2.imwrite(str(tmp_path / "grey8.png"), np.array([[7, 200]], np.uint8))
  grey8, _ = images.read_image(tmp_path / "grey8.png", "f")
  np.testing.assert_array_equal(grey8[0], [[7, 7, 7], [200, 200, 200]])
  cv2.imwrite(str(tmp_path / "rgb8.png"), np.zeros((2, 2, 3), np.uint8))
  stored, hw = images.read_image(tmp_path / "rgb8.png", "f")
  assert stored is None and hw == (2, 2)


@pytest.mark.parametrize("kind", ["float", "missing", "truncated", "garbage"])
def test_bad_images_are_refused_naming_frame_and_file(tmp_path, kind):
  path = tmp_path / {"float": "x.tiff"}.get(kind, "x.png")
  if kind == "float":
    cv2.imwrite(str(path), np.zeros((2, 2), np.float32))
  elif kind == "truncated":
    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8))
    path.write_bytes(path.read_bytes()[:200])
  elif kind == "garbage":
    path.write_bytes(b"not a png at all")
  expected = {"float": "32-bit 'F'", "missing": "is missing", "truncated": "cannot be decoded",
              "garbage": "cannot be decoded"}[kind]
  with pytest.raises(images.ImageError, match=f"frame 'kitti/train/7'.*{path.name}.*{expected}"):
    images.read_image(path, "kitti/train/7")
  assert issubclass(images.ImageError, release.ReleaseError)


def test_image_path_stays_under_the_subset_folder(tmp_path):
  frame = release.Frame("training/image_2/000007.png", "kitti/train/7", 1.0,
                        np.array([9., 9., 4., 4.]), [], subset="kitti", split="train")
  assert images.image_path(tmp_path, frame) == tmp_path / "kitti" / "training/image_2/000007.png"
  escaping = release.Frame("../../etc/passwd", "kitti/train/7", 1.0, np.array([9., 9., 4., 4.]),
                           [], subset="kitti", split="train")
  with pytest.raises(release.ReleaseError, match="kitti/train/7.*escapes"):
    images.image_path(tmp_path, escaping)
